"""`egophi-learn predict`: per-vertex contact, force and object pose from an image or a split."""

from __future__ import annotations

import argparse

from egophi.learn.commands.fit_args import add_fit_arguments, fit_config
from egophi.sim.commands.args import add_object, load_objects, object_specs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint written by fit (.pt)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory for NAME.npz and NAME.png")
    p.add_argument("--image", metavar="IMG", help="RGB image (single prediction)")
    add_object(p, required=False, help_text="the object of --image:")
    p.add_argument("--hands", metavar="HANDS.npz",
                   help="left_verts (VL,3), right_verts (VR,3) camera frame in m; optional *_valid")
    p.add_argument("--intrinsics", metavar="K.json", help='{"K": 3x3 pixels, "image_size": [W, H]}')
    p.add_argument("--box", nargs=4, type=float, metavar=("X0", "Y0", "X1", "Y1"), default=None,
                   help="object box in image pixels (default: the whole image)")
    p.add_argument("--arti", type=float, default=0.0, metavar="A", help="object articulation, rad (default: 0)")
    p.add_argument("--dataset", metavar="DATASET", help="predict a dataset split instead of one image")
    p.add_argument("--split", default="test", help="split of --dataset (default: test)")
    p.add_argument("--batch", type=int, default=8, help="frames per batch for --dataset (default: 8)")
    p.add_argument("--max-pictures", type=int, default=16, metavar="N",
                   help="PNG pictures (prediction beside ground truth) written for --dataset, "
                        "spread over objects, sequences and frames; 0: none (default: 16)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="device (default: auto)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers for --dataset (default: 0)")
    p.add_argument("--cuda-graph", action="store_true",
                   help="--dataset on CUDA: replay the forward from CUDA graphs, one captured per object and "
                        "batch shape (batch-1 latency: BENCHMARKS.md / RESULTS.md)")
    add_fit_arguments(p, "needs --mask, or the masks of --dataset")
    p.add_argument("--mask", metavar="MASK.png", default=None,
                   help="visible-object mask of --image for --fit-pose (pixels > 127 = object)")


def check_args(args: argparse.Namespace) -> None:
    """Option values, checked before --out is created."""
    from egophi.sim.core.errors import InputError

    for flag, value, low in (("--batch", args.batch, 1), ("--max-pictures", args.max_pictures, 0),
                             ("--workers", args.workers, 0)):
        if value < low:
            raise InputError(f"{flag} must be >= {low}, got {value}")
    if args.mask is not None and not args.fit_pose:
        raise InputError("--mask is read only with --fit-pose")
    if args.object is not None:
        if args.dataset is not None:
            raise InputError("--object is for a single --image; --dataset names its objects")
        load_objects(args.object, args)  # a bad object or scale fails before any work
    elif args.units is not None:
        raise InputError("--units applies to the mesh file given to --object")
    fit_config(args)


def run(args: argparse.Namespace) -> int:
    from egophi.sim.core.errors import InputError

    if args.mask is not None and not args.fit_pose:
        raise InputError("--mask is read only with --fit-pose")
    fit_cfg = fit_config(args)
    if args.dataset is not None:
        from egophi.learn.evaluate.predict import predict_split

        paths = predict_split(args.checkpoint, args.dataset, args.split, args.out, batch_size=args.batch,
                              device=args.device, workers=args.workers, max_pictures=args.max_pictures,
                              fit_pose=args.fit_pose, fit_config=fit_cfg, cuda_graph=args.cuda_graph)
        print(f"wrote {len(paths)} predictions to {args.out}")
        return 0
    needed = ("image", "object", "hands", "intrinsics") + (("mask",) if args.fit_pose else ())
    missing = [f"--{k}" for k in needed if getattr(args, k) is None]
    if missing:
        raise InputError(f"single prediction needs {' '.join(missing)} (or use --dataset)")
    from pathlib import Path

    from egophi.learn.evaluate.pictures import PictureInfo, model_description
    from egophi.learn.evaluate.predict import run_model, save_prediction, single_batch
    from egophi.learn.train.checkpoint import load_checkpoint, model_from_checkpoint
    from egophi.learn.train.run_config import resolve_device

    device = resolve_device(args.device)
    ckpt = load_checkpoint(args.checkpoint)
    model, stats, model_cfg = model_from_checkpoint(ckpt, device)
    batch = single_batch(args.image, object_specs(args.object, args.units)[0], args.hands, args.intrinsics, stats,
                         ckpt.get("hand_edges", {}), box=args.box, arti=args.arti,
                         input_size=model_cfg.image_size)
    masks = None
    if args.fit_pose:
        from egophi.learn.evaluate.predict import read_mask

        masks = [read_mask(args.mask, model_cfg.image_size)]
    pred = run_model(model, batch, device, masks=masks, fit_config=fit_cfg,
                     faces=batch["_obj_faces"])[0]
    info = PictureInfo(Path(args.image).stem, None, model_description(args.checkpoint, ckpt))
    path = save_prediction(args.out, Path(args.image).stem, pred, batch["_rgb"], info=info,
                           input_size=model_cfg.image_size)
    print(f"wrote {path} and {path.with_suffix('.png')}")
    return 0
