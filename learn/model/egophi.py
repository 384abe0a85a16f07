# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""The EgoPHI network (paper Sec. 3.5; reference code eth-siplab/EgoPHI `InteractionGNN`).

Stages:

1. ViT patch map `F` (B, C, 14, 14) and its RoI-aligned crop at the object box.
2. Hand vertices: visual feature bilinearly sampled at their projection (`K`) + embedded
   geometry -> MLP.
3. Iterative pose refinement, N iterations from R = I (or the train mean rotation with
   `rot_prior`), tau = 0: object vertex features from the
   RoI map at the current projection, the template coordinates and the geometry relative to
   each hand centre; pose blocks; masked mean pooling; a decoder predicts a 6D rotation
   increment and a translation increment, `R_i = dR_i R_{i-1}`, `tau_i = dtau_i + tau_{i-1}`.
4. Force stage at the final pose: object features re-sampled from the full map + camera
   coordinates, the last pose iteration's hand features, a separate block stack, per-vertex
   heads: contact logit (optionally offset by the train contact log-odds, `contact_prior`),
   magnitude (sigmoid, normalized units; or `typical * exp(.)` with `force_prior`), unit
   direction; `force = contact * magnitude * direction`.

Normalization (paper Sec. 3.4, done inside the model; all outputs are in metres):

- the pose *anchor* `a` is the mean centroid of the valid hands (if neither hand is valid:
  the ray through the box centre at `default_depth_m`); with `box_anchor`, the point of the
  box-centre ray at the mean depth of the valid hand vertices projecting into the box;
- camera-frame coordinates enter as `(v - a) / scene_scale_m`;
- the template enters centred on its centroid `c` and divided by its radius `r`
  (max vertex distance from `c`);
- the translation state `tau` is the object centroid relative to the anchor in scene units, so
  the centroid is `o = a + scene_scale_m * tau`; posed vertices are
  `v = (template - c) R^T + o = template R^T + t` with `t = o - R c` (the output).

Invalid hands (`*_valid` False) are zeroed, masked out of the cross-attention keys, pooled as
zero vectors and their relative-geometry features are zero. A batch padded to a shape bucket
(`learn.data.buckets.pad_batch`) marks its real object vertices in `obj_vertex_valid`: the
padded ones are left out of the template's centroid and radius, the pooled object feature, the
cross-attention keys and the hands' nearest object vertex, so the real vertices' outputs do
not change.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint
from torchvision.ops import roi_align

from egophi.learn.model.backbone import ViTBackbone
from egophi.learn.model.blocks import (
    MESHES,
    InteractionBlock,
    VertexEmbedding,
    VertexHeads,
    context_meshes,
)
from egophi.learn.model.config import ModelConfig
from egophi.learn.model.graph import NeighborTable, build_neighbor_table
from egophi.learn.model.rotation6d import rotation_6d_to_matrix
from egophi.sim.formats.sequence import SIDES

_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def project_points(verts: Float[Tensor, "B V 3"], K: Float[Tensor, "B 3 3"],
                   min_depth: float = 1e-3) -> Float[Tensor, "B V 2"]:
    """Pinhole projection to pixel coordinates (OpenCV: integer = pixel centre).

    Depths are clamped to `min_depth` (m) so points behind the camera stay finite.
    """
    z = verts[..., 2:3].clamp_min(min_depth)
    xy = verts[..., :2] / z
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    return torch.stack([fx * xy[..., 0] + cx + K[:, 0, 1, None] * xy[..., 1],
                        fy * xy[..., 1] + cy], dim=-1)


def sample_at(fmap: Float[Tensor, "B C h w"], grid: Float[Tensor, "B V 2"]
              ) -> Float[Tensor, "B V C"]:
    """Bilinear sample of `fmap` at normalized `grid` coordinates ([-1, 1], border padding)."""
    # Sampled in float32: bf16 grid coordinates would be off by a few hundredths of a cell.
    out = F.grid_sample(fmap.float(), grid[:, None].float(), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out[:, :, 0].transpose(1, 2)


def image_grid(uv: Float[Tensor, "B V 2"], image_size: int) -> Float[Tensor, "B V 2"]:
    """Pixel coordinates -> `grid_sample` coordinates of a map covering the whole image."""
    return (uv + 0.5) * (2.0 / image_size) - 1.0


def box_grid(uv: Float[Tensor, "B V 2"], box: Float[Tensor, "B 4"]) -> Float[Tensor, "B V 2"]:
    """Pixel coordinates -> `grid_sample` coordinates of a map covering `box` (x0, y0, x1, y1,
    pixel-edge coordinates as in `roi_align(aligned=True)`)."""
    lo = box[:, None, :2]
    size = (box[:, None, 2:] - lo).clamp_min(1.0)
    return (uv + 0.5 - lo) / size * 2.0 - 1.0


def proximity_offsets(obj: Float[Tensor, "B VO 3"], hands: dict[str, Tensor],
                      valid: dict[str, Tensor], length_m: float = 0.02,
                      obj_valid: Bool[Tensor, "B VO"] | None = None
                      ) -> tuple[Float[Tensor, "B VO 3"], dict[str, Tensor]]:
    """Offsets to the nearest vertex of the other side, squashed as `r / (length_m + |r|)`.

    Returns the object's offsets to the nearest valid hand vertex (zero where no hand is
    valid) and each hand's offsets to the nearest real object vertex (`obj_valid`; zero for an
    invalid hand).
    """
    def squash(r: Tensor) -> Tensor:
        return r / (length_m + r.norm(dim=-1, keepdim=True))

    sides = list(hands)
    pts = torch.cat([hands[m] for m in sides], dim=1)
    ok = torch.cat([valid[m][:, None].expand(-1, hands[m].shape[1]) for m in sides], dim=1)
    dist = torch.cdist(obj, pts).masked_fill(~ok[:, None], float("inf"))
    idx = dist.argmin(dim=2)
    near = torch.gather(pts, 1, idx[..., None].expand(-1, -1, 3)) - obj
    any_hand = ok.any(dim=1)[:, None, None].to(obj.dtype)
    hand_out = {}
    for m in sides:
        d = torch.cdist(hands[m], obj)
        if obj_valid is not None:
            d = d.masked_fill(~obj_valid[:, None], float("inf"))
        j = d.argmin(dim=2)
        r = torch.gather(obj, 1, j[..., None].expand(-1, -1, 3)) - hands[m]
        hand_out[m] = squash(r) * valid[m][:, None, None].to(obj.dtype)
    return squash(near) * any_hand, hand_out


def masked_mean(h: Float[Tensor, "B V D"], valid: Bool[Tensor, " B"],
                vertex_valid: Bool[Tensor, "B V"] | None = None) -> Float[Tensor, "B D"]:
    """Mean over the (real, `vertex_valid`) vertices; zero for samples whose mesh is invalid."""
    if vertex_valid is None:
        mean = h.mean(dim=1)
    else:
        w = vertex_valid.to(h.dtype)[..., None]
        mean = (h * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)
    return mean * valid[:, None].to(h.dtype)


def _no_autocast(device: torch.device):
    """Pose composition and projection stay in float32 under bf16 autocast."""
    if device.type in ("cuda", "cpu"):
        return torch.autocast(device_type=device.type, enabled=False)
    return contextlib.nullcontext()


class EgoPHI(nn.Module):
    """Image + hands + object template -> object pose, per-vertex contact and force.

    Args:
      cfg: architecture (`egophi.learn.model.config.ModelConfig`).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.backbone = ViTBackbone(cfg.backbone, cfg.backbone_weights, cfg.image_size,
                                    depth=cfg.backbone_depth, embed_dim=cfg.backbone_embed_dim,
                                    num_heads=cfg.backbone_num_heads)
        c = self.backbone.embed_dim
        self.hand_embed = VertexEmbedding(c, 1, d)      # visual + camera geometry
        self.pose_embed = VertexEmbedding(c, 3, d)      # RoI visual + template + rel. L + rel. R
        # full-map visual + camera geometry (+ the offset to the nearest hand vertex)
        self.force_embed = VertexEmbedding(c, 2 if cfg.force_proximity else 1, d)
        self.hand_proximity = nn.Linear(3, d) if cfg.force_proximity else None

        def stack(n: int) -> nn.ModuleList:
            return nn.ModuleList(InteractionBlock(d, cfg.num_heads, cfg.ffn_ratio,
                                                  cfg.gat_negative_slope,
                                                  cfg.selective_recompute) for _ in range(n))

        self.pose_blocks = stack(cfg.num_pose_blocks)
        self.force_blocks = stack(cfg.num_force_blocks)
        self.pose_decoder = nn.Sequential(nn.Linear(3 * d, d), nn.GELU(), nn.Linear(d, d),
                                          nn.GELU())
        self.head_rot = nn.Linear(d, 6)
        self.head_trans = nn.Linear(d, 3)
        # Start near the identity increment so early iterations do not fling the object away;
        # the weights' scale also scales the pose losses' gradient into the decoder, the pose
        # blocks and the backbone (`pose_head_init_std`).
        for head, bias in ((self.head_rot, _IDENTITY_6D), (self.head_trans, (0.0,) * 3)):
            nn.init.normal_(head.weight, std=cfg.pose_head_init_std)
            with torch.no_grad():
                head.bias.copy_(torch.tensor(bias))
        self.hand_head = VertexHeads(d)
        self.object_head = VertexHeads(d)

    # ------------------------------------------------------------------ geometry helpers
    def _anchor(self, hand_verts: dict[str, Tensor], valid: dict[str, Tensor],
                K: Tensor, box: Tensor) -> Float[Tensor, "B 3"]:
        """The pose anchor (see the module docstring and `ModelConfig.box_anchor`)."""
        w = {m: valid[m].to(K.dtype)[:, None] for m in SIDES}
        count = w["left"] + w["right"]
        hands = sum(w[m] * hand_verts[m].mean(dim=1) for m in SIDES) / count.clamp_min(1.0)
        centre = torch.stack([(box[:, 0] + box[:, 2]) * 0.5 - 0.5,
                              (box[:, 1] + box[:, 3]) * 0.5 - 0.5,
                              torch.ones_like(box[:, 0])], dim=-1)
        # K^-1 [u, v, 1] of the pinhole K of `project_points` (upper triangular, last row
        # 0 0 1) in closed form: `linalg.solve` checks its result on the host, which no CUDA
        # graph can capture.
        y = (centre[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
        x = (centre[:, 0] - K[:, 0, 2] - K[:, 0, 1] * y) / K[:, 0, 0]
        ray = torch.stack([x, y, torch.ones_like(x)], dim=-1)          # unit depth
        default = torch.full_like(count, self.cfg.default_depth_m)
        if not self.cfg.box_anchor:
            return torch.where(count > 0, hands, ray * default)
        pts = torch.cat([hand_verts[m] for m in SIDES], dim=1)
        uv = project_points(pts, K) + 0.5                             # continuous coordinates
        inside = torch.cat([valid[m][:, None].expand(-1, hand_verts[m].shape[1]) for m in SIDES],
                           dim=1)
        inside = (inside & (uv[..., 0] >= box[:, 0:1]) & (uv[..., 0] < box[:, 2:3])
                  & (uv[..., 1] >= box[:, 1:2]) & (uv[..., 1] < box[:, 3:4])).to(K.dtype)
        n_in = inside.sum(dim=1, keepdim=True)
        z_in = (pts[..., 2] * inside).sum(dim=1, keepdim=True) / n_in.clamp_min(1.0)
        z = torch.where(n_in > 0, z_in, torch.where(count > 0, hands[:, 2:3], default))
        return ray * z

    def graphs(self, edges: dict[str, Tensor], num_vertices: dict[str, int],
               width: dict[str, int] | None = None) -> dict[str, NeighborTable]:
        """Neighbour tables of the three meshes (see `build_neighbor_table`; `width`: the
        smallest table width per mesh, for shape buckets)."""
        width = width or {}
        return {m: build_neighbor_table(edges[m], num_vertices[m], width.get(m, 1))
                for m in MESHES}

    def run_blocks(self, blocks: nn.ModuleList, feats: dict[str, Tensor],
                   graphs: dict[str, NeighborTable], key_masks: dict[str, Tensor | None]
                   ) -> dict[str, Tensor]:
        """Apply a block stack to the whole batch (the baseline overrides this)."""
        recompute = self.cfg.activation_checkpointing and self.training and torch.is_grad_enabled()
        for block in blocks:
            if recompute:
                feats = checkpoint(block, feats, graphs, key_masks, use_reentrant=False)
            else:
                feats = block(feats, graphs, key_masks)
        return feats

    # ------------------------------------------------------------------ forward
    def prepare(self, batch: dict) -> tuple[dict, dict]:
        """(neighbour tables, key masks) of a batch: the forward's only host-synchronizing
        steps, computed once for a fixed-shape batch (CUDA graphs, `torch.compile` without
        graph breaks) and passed to `forward(prepared=...)`."""
        device = batch["image"].device
        valid = {m: batch[f"{m}_valid"].to(device=device, dtype=torch.bool) for m in SIDES}
        valid["object"] = torch.ones_like(valid["left"])
        nv = {m: batch[f"{m}_verts"].shape[1] for m in SIDES}
        nv["object"] = batch["obj_template"].shape[1]
        bucket = batch.get("bucket") or {}
        width = {"object": bucket["neighbor_width"]} if "neighbor_width" in bucket else None
        obj_valid = batch.get("obj_vertex_valid")
        if obj_valid is not None:
            obj_valid = obj_valid.to(device=device, dtype=torch.bool)
        return (self.graphs({m: e.to(device) for m, e in batch["edges"].items()}, nv, width),
                self.key_masks(valid, nv, obj_valid))

    def forward(self, batch: dict, force_pose: tuple[Tensor, Tensor] | None = None,
                prepared: tuple[dict, dict] | None = None) -> dict:
        """Run the network on a batch (contract: docs/INTERFACES.md, learn section).

        Args:
          batch: dict with `image (B,3,S,S)`, `K (B,3,3)`, `box (B,4)`, `left_verts (B,VL,3)`,
            `right_verts (B,VR,3)`, `left_valid`, `right_valid (B,)` bool,
            `obj_template (B,VO,3)`, `edges` {mesh: (2,E) int64}. Targets are ignored.
          force_pose: optional object pose (R (B,3,3), t (B,3)) for the force stage instead of
            the last refinement iteration's (e.g. after `learn.evaluate.pose_fit`); `pose` still
            reports the refinement's own iterations.
          prepared: `prepare(batch)`, computed beforehand (else here).

        Returns:
          dict with `pose`: list over iterations of {`R` (B,3,3), `t` (B,3),
          `verts` (B,VO,3) metres}; and per mesh (`left`, `right`, `object`):
          {`contact_logit` (B,V), `contact` (B,V), `force_mag` (B,V) >= 0,
          `force_dir` (B,V,3) unit, `force` (B,V,3)}, all float32.
        """
        cfg = self.cfg
        image, K, box = batch["image"], batch["K"].float(), batch["box"].float()
        device = image.device
        valid = {m: batch[f"{m}_valid"].to(device=device, dtype=torch.bool)
                 for m in SIDES}
        valid["object"] = torch.ones_like(valid["left"])
        hand_verts = {m: batch[f"{m}_verts"].float() * valid[m][:, None, None]
                      for m in SIDES}
        template = batch["obj_template"].float()
        obj_valid = batch.get("obj_vertex_valid")  # (B, VO) bool of a padded batch, else None
        if obj_valid is not None:
            obj_valid = obj_valid.to(device=device, dtype=torch.bool)
        graphs, key_masks = self.prepare(batch) if prepared is None else prepared

        fmap = self.backbone(image)
        grid_h = fmap.shape[-2]
        rois = torch.cat([torch.arange(len(box), device=device, dtype=box.dtype)[:, None], box],
                         dim=1)
        roi_map = roi_align(fmap, rois.to(fmap.dtype), output_size=tuple(fmap.shape[-2:]),
                            spatial_scale=grid_h / cfg.image_size, sampling_ratio=2,
                            aligned=True)
        scale = cfg.scene_scale_m

        with _no_autocast(device):
            centres = {m: hand_verts[m].mean(dim=1) for m in SIDES}
            anchor = self._anchor(hand_verts, valid, K, box)
            if obj_valid is None:
                obj_centre = template.mean(dim=1)                              # (B, 3)
                spread = (template - obj_centre[:, None]).norm(dim=-1)
            else:
                w = obj_valid.to(template.dtype)
                obj_centre = ((template * w[..., None]).sum(dim=1)
                              / w.sum(dim=1, keepdim=True).clamp_min(1.0))
                spread = (template - obj_centre[:, None]).norm(dim=-1) * w
            radius = spread.amax(dim=1).clamp_min(1e-4)
            local = (template - obj_centre[:, None]) / radius[:, None, None]   # (B, VO, 3)
            hand_uv = {m: project_points(hand_verts[m], K) for m in SIDES}

        feats0 = {m: self.hand_embed(sample_at(fmap, image_grid(hand_uv[m], cfg.image_size)),
                                     (hand_verts[m] - anchor[:, None]) / scale)
                  for m in SIDES}

        def posed(R: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
            centre = anchor + scale * tau
            verts = radius[:, None, None] * local @ R.transpose(1, 2) + centre[:, None]
            return verts, centre - (R @ obj_centre[..., None])[..., 0]

        R = self._initial_rotation(batch, len(box), device)
        tau = torch.zeros(len(box), 3, device=device)
        with _no_autocast(device):
            verts, _ = posed(R, tau)
        poses, feats = [], dict(feats0)
        for _ in range(cfg.pose_iterations):
            with _no_autocast(device):
                grid = box_grid(project_points(verts, K), box)
                rel = {m: (verts - centres[m][:, None]) / scale * valid[m][:, None, None]
                       for m in SIDES}
            h_obj = self.pose_embed(sample_at(roi_map, grid), local, rel["left"], rel["right"])
            feats = self.run_blocks(self.pose_blocks, {**feats0, "object": h_obj}, graphs,
                                    key_masks)
            pooled = torch.cat([masked_mean(feats[m], valid[m],
                                            obj_valid if m == "object" else None)
                                for m in MESHES], dim=-1)
            z = self.pose_decoder(pooled)
            d6, dtau = self.head_rot(z).float(), self.head_trans(z).float()
            with _no_autocast(device):
                R = rotation_6d_to_matrix(d6) @ R
                tau = tau + dtau
                verts, t = posed(R, tau)
            poses.append({"R": R, "t": t, "verts": verts})

        if force_pose is not None:
            R_f, t_f = (x.to(device).float() for x in force_pose)
            verts = template @ R_f.transpose(1, 2) + t_f[:, None]
        out: dict = {"pose": poses}
        out.update(self._force_stage(batch, fmap, verts, anchor, hand_verts, valid,
                                     {m: feats[m] for m in SIDES}, graphs, key_masks))
        return out

    def _force_stage(self, batch: dict, fmap: Tensor, verts: Tensor, anchor: Tensor,
                     hand_verts: dict[str, Tensor], valid: dict[str, Tensor],
                     hand_feats: dict[str, Tensor], graphs: dict, key_masks: dict) -> dict:
        """Stage 4 at the posed object `verts`: per-mesh heads (see `forward`'s Returns)."""
        cfg, device = self.cfg, fmap.device
        with _no_autocast(device):
            grid = image_grid(project_points(verts, batch["K"].float()), cfg.image_size)
        geometry = [(verts - anchor[:, None]) / cfg.scene_scale_m]
        if cfg.force_proximity:
            with _no_autocast(device):
                obj_valid = batch.get("obj_vertex_valid")
                if obj_valid is not None:
                    obj_valid = obj_valid.to(device=device, dtype=torch.bool)
                obj_near, hand_near = proximity_offsets(verts, hand_verts, valid,
                                                        obj_valid=obj_valid)
            geometry.append(obj_near)
            hand_feats = {m: hand_feats[m] + self.hand_proximity(hand_near[m].to(hand_feats[m].dtype))
                          for m in SIDES}
        h_obj = self.force_embed(sample_at(fmap, grid), *geometry)
        feats = self.run_blocks(self.force_blocks, {**hand_feats, "object": h_obj}, graphs,
                                key_masks)
        out = {}
        for m in MESHES:
            prior, typical = self._priors(batch, m, device)
            out[m] = (self.object_head if m == "object" else self.hand_head)(feats[m], prior,
                                                                             typical)
        return out

    def _initial_rotation(self, batch: dict, n: int, device) -> Float[Tensor, "B 3 3"]:
        """R_0: the identity, or the train mean rotation `batch["rot_init"]` (`rot_prior`)."""
        if not self.cfg.rot_prior:
            return torch.eye(3, device=device).expand(n, 3, 3)
        rot = batch.get("rot_init")
        if rot is None:
            raise ValueError("rot_prior needs batch['rot_init'] (train statistics)")
        return rot.to(device).float().reshape(3, 3).expand(n, 3, 3)

    def _priors(self, batch: dict, mesh: str, device) -> tuple[Tensor | None, Tensor | None]:
        """Contact log-odds and typical magnitude of a mesh from the batch's train statistics
        (`contact_prior` / `force_prior`); ValueError when the batch lacks them."""
        prior = typical = None
        if self.cfg.contact_prior:
            freq = (batch.get("contact_freq") or {}).get(mesh)
            if freq is None:
                raise ValueError("contact_prior needs batch['contact_freq'] (train statistics)")
            freq = freq.to(device).float().clamp(1e-3, 1.0 - 1e-3)
            prior = torch.log(freq) - torch.log1p(-freq)
        if self.cfg.force_prior:
            value = (batch.get("force_typical") or {}).get(mesh)
            if value is None:
                raise ValueError("force_prior needs batch['force_typical'] (train statistics)")
            typical = torch.as_tensor(value, dtype=torch.float32, device=device).clamp_min(1e-6)
            if mesh == "object" and self.cfg.object_force_prior == "vertex":
                per_vertex = (batch.get("force_mean") or {}).get(mesh)
                if per_vertex is None:
                    raise ValueError("object_force_prior='vertex' needs batch['force_mean']")
                typical = torch.maximum(per_vertex.to(device).float(), 0.1 * typical)
            elif self.cfg.object_force_prior not in ("mesh", "vertex"):
                raise ValueError(f"unknown object_force_prior {self.cfg.object_force_prior!r}")
        return prior, typical

    @staticmethod
    @torch.compiler.disable  # data-dependent branch: keep it out of compiled graphs
    def key_masks(valid: dict[str, Tensor], num_vertices: dict[str, int],
                  obj_valid: Tensor | None = None) -> dict[str, Tensor | None]:
        """Cross-attention key masks per mesh: the keys of invalid hands and of padded object
        vertices (`obj_valid` False) are masked. None everywhere when every hand is valid and
        no vertex is padded, so that SDPA may use its mask-free (flash) kernel; always masks
        with `obj_valid` (one graph for any valid flags)."""
        if obj_valid is None and bool((valid["left"] & valid["right"]).all()):
            return dict.fromkeys(MESHES)

        def keys(o: str) -> Tensor:
            if o == "object" and obj_valid is not None:
                return obj_valid
            return valid[o][:, None].expand(-1, num_vertices[o])

        return {m: torch.cat([keys(o) for o in context_meshes(m)], dim=1) for m in MESHES}

    # ------------------------------------------------------------------ cost model
    def forward_flops(self, num_vertices: dict[str, int], num_edges: dict[str, int]
                      ) -> dict[str, int]:
        """Analytic forward FLOPs (2 per multiply-add) of one sample, per component.

        Args:
          num_vertices: mesh -> V.
          num_edges: mesh -> directed GAT edges including self-loops (`NeighborTable.num_edges`).

        Returns:
          dict `backbone`, `embeddings`, `gat`, `cross_attention`, `ffn`, `heads`, `total`.
        """
        vit = self.backbone.vit
        c = self.backbone.embed_dim
        patches = self.backbone.grid_size[0] * self.backbone.grid_size[1]
        tokens = patches + self.backbone.num_prefix_tokens
        mlp_hidden = vit.blocks[0].mlp.fc1.out_features
        per_layer = (2 * tokens * c * 3 * c + 2 * 2 * tokens * tokens * c + 2 * tokens * c * c
                     + 2 * 2 * tokens * c * mlp_hidden)
        patch = self.backbone.patch_size
        backbone = 2 * patches * 3 * patch * patch * c + len(vit.blocks) * per_layer
        iters = self.cfg.pose_iterations
        vl, vr, vo = (num_vertices[m] for m in MESHES)
        embeddings = (self.hand_embed.flops(vl + vr) + iters * self.pose_embed.flops(vo)
                      + self.force_embed.flops(vo))
        flops = {"backbone": backbone, "embeddings": embeddings, "gat": 0,
                 "cross_attention": 0, "ffn": 0}
        block_runs = [(b, iters) for b in self.pose_blocks] + [(b, 1) for b in self.force_blocks]
        for block, runs in block_runs:
            for k, v in block.flops(num_vertices, num_edges).items():
                flops[k] += runs * v
        d = self.cfg.d_model
        decoder = iters * 2 * (3 * d * d + d * d + d * 9)
        flops["heads"] = (decoder + self.hand_head.flops(vl + vr)
                          + self.object_head.flops(vo))
        flops["total"] = sum(flops.values())
        return flops


def build_model(cfg: ModelConfig) -> EgoPHI:
    """Build `EgoPHI` for a config (the one builder of all variants)."""
    return EgoPHI(cfg)
