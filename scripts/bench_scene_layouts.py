"""MJX `put_model` / compile cost and collision parity of the hand-sphere layouts of a scene.

Layouts (DESIGN.md "MuJoCo realization": one sphere per kept hand vertex):
  contype   one mocap body per sphere, pairs from contype/conaffinity (the original build)
  explicit  one mocap body per sphere, every geom contype = conaffinity = 0, one `<pair>` per
            sphere-piece pair (`build-scene --pair-mode explicit`, the default)
  shared    all spheres of a hand as geoms of ONE mocap body (contype filtering, the two hand
            bodies excluded from each other); per frame the sphere centres are
            written into `geom_xpos` after kinematics (C MuJoCo: after `mj_kinematics`, before
            `mj_collision`, with the midphase BVH disabled since it is built from rest
            positions). Built here only, not by `build-scene`.

For each object and hand size it prints put_model / make_data / jit-compile seconds (MJX
kinematics + collision, vmapped over a batch), C `mj_collision` microseconds per frame, and
whether each layout's contacts equal the `contype` layout's on random frames: the set of
(sphere, piece) pairs with dist < 0 and their distances (C MuJoCo and MJX separately).

Run (CPU or GPU; `--skip-contype` avoids the slow baseline):
    python scripts/bench_scene_layouts.py --objects box_lid laptop --verts 634 778
"""

from __future__ import annotations

import argparse
import tempfile
import time
import types
from pathlib import Path

import numpy as np

PARITY_TOL = 1e-6  # m: same collision function on the same float inputs -> same distance


def fake_hands(num_verts: int, seed: int = 0) -> dict:
    """Hands with `num_verts` vertices (only the count matters for the model's size)."""
    from egophi.sim.hands.load import load_hand

    base = load_hand("builtin", "right")
    rng = np.random.default_rng(seed)
    v = np.asarray(base.v_template, np.float64)
    extra = v[rng.integers(0, len(v), max(0, num_verts - len(v)))] + rng.normal(0, 1e-3, (max(0, num_verts - len(v)), 3))
    v = np.concatenate([v, extra])[:num_verts]
    h = types.SimpleNamespace(v_template=v, faces=np.asarray(base.faces))
    return {"left": h, "right": h}


def shared_model(scene, disable_midphase: bool = True):
    """The scene with every hand's spheres on one mocap body -> (model, side -> geom ids).

    Rewrites scene.xml (MjSpec.delete of ~1,000 bodies takes most of a minute): per-vertex
    bodies become geoms of `<side>_hand` at their rest positions, explicit pairs are dropped.
    """
    import xml.etree.ElementTree as ET

    import mujoco

    root = ET.parse(scene.root / "scene.xml").getroot()
    world = root.find("worldbody")
    for side in ("left", "right"):
        kept = scene.kept_verts[side]
        if not len(kept):
            continue
        hand = ET.SubElement(world, "body", name=f"{side}_hand", mocap="true", pos="0 0 0")
        for v in kept:
            body = next(b for b in world.findall("body") if b.get("name") == f"{side}_v{v:04d}")
            geom = body.find("geom")
            geom.set("name", f"{side}_t{v:04d}")
            geom.set("pos", body.get("pos", "0 0 0"))
            geom.set("contype", "1")
            geom.set("conaffinity", "0")
            hand.append(geom)
            world.remove(body)
    for geom in root.iter("geom"):
        if geom.get("type") == "mesh":
            geom.set("contype", "0")
            geom.set("conaffinity", "1")
    contact = root.find("contact")
    if contact is not None:
        root.remove(contact)
    if all(len(scene.kept_verts[s]) for s in ("left", "right")):
        # without it MJX's geom_pairs walks all left x right sphere pairs (quadratic)
        ET.SubElement(root, "contact").append(ET.Element("exclude", body1="left_hand",
                                                          body2="right_hand"))
    if disable_midphase:  # C MuJoCo's midphase BVH is built from the rest positions
        option = root.find("option")
        if option is None:
            option = ET.SubElement(root, "option")
        flag = option.find("flag")
        if flag is None:
            flag = ET.SubElement(option, "flag")
        flag.set("midphase", "disable")
    path = scene.root / "scene_shared.xml"
    path.write_text(ET.tostring(root, encoding="unicode"))
    model = mujoco.MjModel.from_xml_path(str(path))
    ids = {s: np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{s}_t{v:04d}")
                        for v in scene.kept_verts[s]], np.int64) for s in ("left", "right")}
    return model, ids


def frames(scene, obj, num_frames: int, seed: int = 1):
    """Random object poses + hand vertices scattered within ~2 delta of the object surface."""
    rng = np.random.default_rng(seed)
    arti = rng.uniform(*obj.arti_range, num_frames) if obj.num_parts > 1 else np.zeros(num_frames)
    zero = np.zeros((num_frames, 3))
    posed = obj.pose(arti, zero, zero)
    import trimesh

    out = []
    for f in range(num_frames):
        mesh = trimesh.Trimesh(posed[f], obj.faces, process=False)
        n = sum(len(scene.kept_verts[s]) for s in ("left", "right"))
        pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed + f)
        pts = pts + mesh.face_normals[face] * rng.uniform(-0.005, 0.04, (n, 1))
        out.append(pts)
    return scene.qpos_for(arti, zero, zero), np.stack(out)


def c_contacts(model, qpos, points, sphere_ids, mocap_ids=None):
    """C MuJoCo: {(sphere geom index in `sphere_ids`, piece geom id): dist} and µs per frame."""
    import mujoco

    data = mujoco.MjData(model)
    slot = {int(g): i for i, g in enumerate(sphere_ids)}
    result, spent = [], 0.0
    for f in range(len(qpos)):
        data.qpos[:] = qpos[f]
        if mocap_ids is not None:
            data.mocap_pos[mocap_ids] = points[f]
        mujoco.mj_kinematics(model, data)
        if mocap_ids is None:
            data.geom_xpos[sphere_ids] = points[f]
        t = time.perf_counter()
        mujoco.mj_collision(model, data)
        spent += time.perf_counter() - t
        found = {}
        for c in data.contact[:data.ncon]:
            g = (int(c.geom[0]), int(c.geom[1]))
            s = slot.get(g[0], slot.get(g[1]))
            if c.dist < 0:
                found[(s, g[1] if g[0] in slot else g[0])] = float(c.dist)
        result.append(found)
    return result, 1e6 * spent / len(qpos)


def mjx_contacts(model, qpos, points, sphere_ids, mocap_ids=None, batch: int = 8):
    """MJX (jit + vmap): same dict per frame, plus put_model / make_data / compile seconds."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    t = time.perf_counter()
    m = mjx.put_model(model)
    t_put = time.perf_counter() - t
    t = time.perf_counter()
    d0 = mjx.make_data(m)
    t_data = time.perf_counter() - t
    sid = jnp.asarray(sphere_ids)

    def one(q, p):
        d = d0.replace(qpos=q.astype(d0.qpos.dtype))
        if mocap_ids is not None:
            d = d.replace(mocap_pos=d.mocap_pos.at[jnp.asarray(mocap_ids)].set(p))
        d = mjx.kinematics(m, d)
        if mocap_ids is None:
            d = d.replace(geom_xpos=d.geom_xpos.at[sid].set(p))
        c = mjx.collision(m, d)._impl.contact
        return c.dist, c.geom

    fn = jax.jit(jax.vmap(one))
    F = len(qpos)
    qb = np.concatenate([qpos, np.repeat(qpos[-1:], (-F) % batch, 0)]).astype(np.float32)
    pb = np.concatenate([points, np.repeat(points[-1:], (-F) % batch, 0)]).astype(np.float32)
    t = time.perf_counter()
    compiled = fn.lower(qb[:batch], pb[:batch]).compile()
    t_compile = time.perf_counter() - t
    slot = {int(g): i for i, g in enumerate(sphere_ids)}
    result = []
    for lo in range(0, F, batch):
        dist, geom = jax.device_get(compiled(qb[lo:lo + batch], pb[lo:lo + batch]))
        for f in range(min(batch, F - lo)):
            found = {}
            for dd, (g0, g1) in zip(dist[f], geom[f]):
                if dd < 0 and (int(g0) in slot or int(g1) in slot):
                    s = slot.get(int(g0), slot.get(int(g1)))
                    found[(s, int(g1) if int(g0) in slot else int(g0))] = float(dd)
            result.append(found)
    return result, {"put_model_s": t_put, "make_data_s": t_data, "compile_s": t_compile}


def same(a: list, b: list) -> str:
    """'yes' if every frame has the same touching pairs with distances within PARITY_TOL."""
    worst, keys = 0.0, 0
    for fa, fb in zip(a, b):
        if set(fa) != set(fb):
            keys += len(set(fa) ^ set(fb))
            continue
        worst = max([worst] + [abs(fa[k] - fb[k]) for k in fa])
    n = sum(len(f) for f in a)
    return ("yes" if not keys and worst <= PARITY_TOL else "NO") + f" ({n} hits, {keys} differ, max |ddist| {worst:.1e})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["box_lid", "laptop"])
    ap.add_argument("--verts", nargs="+", type=int, default=[634, 778], help="vertices per hand")
    ap.add_argument("--frames", type=int, default=16, help="parity frames")
    ap.add_argument("--skip-contype", action="store_true", help="skip the slow contype baseline")
    args = ap.parse_args()
    from egophi.sim.objects.load import load_object
    from egophi.sim.scene.build import build_scene

    rows = [("object", "spheres", "layout", "build s", "put_model s", "make_data s", "compile s",
             "C us/frame", "C == contype", "MJX == contype")]
    tmp = Path(tempfile.mkdtemp(prefix="egophi_layouts_"))
    for name in args.objects:
        obj = load_object(name)
        for nv in args.verts:
            hands = fake_hands(nv)
            scenes = {}
            for mode in ("contype", "explicit"):
                t = time.perf_counter()
                scenes[mode] = build_scene(obj, tmp / f"{name}_{nv}_{mode}", hands=hands,
                                           progress=False, pair_mode=mode)
                scenes[mode + "_build"] = time.perf_counter() - t
            base = scenes["explicit"]
            sph = np.concatenate([base.sphere_geom_ids[s] for s in ("left", "right")])
            moc = np.concatenate([base.mocap_ids[s] for s in ("left", "right")])
            qpos, pts = frames(base, obj, args.frames)
            t = time.perf_counter()
            shared, shared_ids = shared_model(base)
            t_shared = scenes["explicit_build"] + time.perf_counter() - t
            ssph = np.concatenate([shared_ids[s] for s in ("left", "right")])
            layouts = [("explicit", base.model, sph, moc, scenes["explicit_build"]),
                       ("shared", shared, ssph, None, t_shared)]
            if not args.skip_contype:
                c = scenes["contype"]
                layouts.insert(0, ("contype", c.model,
                                   np.concatenate([c.sphere_geom_ids[s] for s in ("left", "right")]),
                                   np.concatenate([c.mocap_ids[s] for s in ("left", "right")]),
                                   scenes["contype_build"]))
            ref_c = ref_x = None
            for layout, model, ids, mocap, t_build in layouts:
                cc, us = c_contacts(model, qpos, pts, ids, mocap)
                xc, times = mjx_contacts(model, qpos, pts, ids, mocap)
                if ref_c is None:
                    ref_c, ref_x = cc, xc
                rows.append((name, f"2x{nv}", layout, f"{t_build:.2f}",
                             f"{times['put_model_s']:.2f}", f"{times['make_data_s']:.2f}",
                             f"{times['compile_s']:.2f}", f"{us:.0f}", same(ref_c, cc),
                             same(ref_x, xc)))
                print("  ".join(rows[-1]), flush=True)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print()
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    print(f"(reference layout for the parity columns: {layouts[0][0]}; scenes in {tmp})")


if __name__ == "__main__":
    main()
