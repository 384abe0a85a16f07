# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""ViT backbone returning the patch feature map (paper Sec. 3.5.1, "Visual and Geometric Feature
Extraction"; reference code eth-siplab/EgoPHI `VisualBackbone`).

The timm model is built with random weights (`pretrained=False`); optional weights come from a
local file only. The classification head is removed and prefix tokens (class / register tokens)
are dropped, so the output is the `(B, C, H/16, W/16)` grid of patch tokens after the final norm.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor, nn

from egophi.sim.core.errors import InputError


def load_state_dict_file(path: str | os.PathLike) -> dict[str, Tensor]:
    """Read a state dict from a local `.pth` / `.pt` / `.bin` / `.safetensors` file.

    Wrappers `{"state_dict": ...}`, `{"model": ...}` and `{"model_state": ...}` are unwrapped;
    a `module.` prefix (DistributedDataParallel) is stripped.

    Raises:
      InputError: missing or unreadable file, or no tensor dict inside.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("backbone weights not found", path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path), device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip / safetensors header errors
        raise InputError(f"cannot read weights ({type(e).__name__}: {e})", path) from None
    for key in ("state_dict", "model", "model_state"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise InputError("no state dict of tensors in the file", path)
    return {k.removeprefix("module."): v for k, v in state.items()}


class ViTBackbone(nn.Module):
    """timm ViT -> patch feature map.

    Args:
      name: timm model name (e.g. `vit_base_patch16_224`).
      weights: local weights file (`.pth`, `.safetensors`, or timm/big_vision `.npz`); None =
        random init.
      image_size: input side in pixels.
      **overrides: timm constructor overrides (`depth`, `embed_dim`, `num_heads`); None values
        are ignored.

    Raises:
      InputError: unreadable weights, or weights whose tensors do not fit the model.
      ValueError: unknown timm model name.
    """

    def __init__(self, name: str, weights: str | os.PathLike | None = None,
                 image_size: int = 224, **overrides):
        super().__init__()
        import timm

        if not timm.is_model(name):
            raise ValueError(f"unknown timm model {name!r}")
        kwargs = {k: v for k, v in overrides.items() if v is not None}
        self.vit = timm.create_model(name, pretrained=False, num_classes=0, img_size=image_size,
                                     **kwargs)
        self.num_prefix_tokens = int(getattr(self.vit, "num_prefix_tokens", 1))
        self.grid_size = tuple(self.vit.patch_embed.grid_size)
        self.embed_dim = int(self.vit.embed_dim)
        self.patch_size = image_size // self.grid_size[0]
        if weights is not None:
            self.load_weights(weights)

    def load_weights(self, path: str | os.PathLike) -> None:
        """Load backbone weights from a local file; classifier-head tensors are ignored.

        Raises:
          InputError: unreadable file, missing backbone tensors or shape mismatches.
        """
        path = Path(path)
        if path.suffix == ".npz":
            if not path.is_file():
                raise InputError("backbone weights not found", path)
            try:
                self.vit.load_pretrained(str(path))
            except Exception as e:
                raise InputError(f"cannot load .npz ViT weights ({type(e).__name__}: {e})",
                                 path) from None
            return
        state = load_state_dict_file(path)
        state = {k.removeprefix("vit."): v for k, v in state.items()
                 if not k.removeprefix("vit.").startswith("head.")}
        own = self.vit.state_dict()
        bad = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
        if bad:
            raise InputError(f"{len(bad)} tensors do not fit {type(self.vit).__name__} "
                             f"(first: {bad[0]} {tuple(state[bad[0]].shape)} vs "
                             f"{tuple(own[bad[0]].shape)})", path)
        missing = [k for k in own if k not in state]
        if missing:
            raise InputError(f"{len(missing)} backbone tensors missing (first: {missing[0]})",
                             path)
        self.vit.load_state_dict({k: v for k, v in state.items() if k in own}, strict=True)

    def forward(self, image: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B C Hp Wp"]:
        """Patch features of an ImageNet-normalized image batch.

        Args:
          image: `(B, 3, H, W)` with `H = W = image_size`.

        Returns:
          `(B, C, H / patch, W / patch)` patch tokens, prefix tokens removed.
        """
        tokens = self.vit.forward_features(image)[:, self.num_prefix_tokens:]
        b, n, c = tokens.shape
        h, w = self.grid_size
        return tokens.transpose(1, 2).reshape(b, c, h, w)
