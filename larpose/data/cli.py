"""`larpose data synth|index|combine|coverage|map|references`: render the offline benchmark, index or
combine 7Scenes-layout folders, score their coverage, add a scene map or reference views to a bundle."""

from __future__ import annotations

import argparse
from pathlib import Path

from larpose.argtypes import fraction
from larpose.matching import DESCRIPTOR_BYTES, KeyframeConfig
from larpose.synth.plan import SPLIT_ORDER, SynthConfig


def _resolution(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return width, height


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="render or index datasets")
    sub = data.add_subparsers(dest="data_command", required=True, metavar="STEP")

    synth = sub.add_parser(
        "synth",
        help="render the offline multi-scene retail benchmark in 7Scenes layout",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    defaults = SynthConfig()
    synth.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    synth.add_argument("--scenes", nargs="+", default=None, help="scene names (default: all)")
    synth.add_argument("--sequences", type=int, nargs=3, metavar=("TRAIN", "VAL", "TEST"),
                       default=tuple(defaults.sequence_count(s) for s in SPLIT_ORDER),
                       help="train, validation and test walks per scene")
    synth.add_argument("--frames", type=int, default=defaults.frames_per_sequence, help="frames per walk (2 cm apart)")
    synth.add_argument("--strides", type=int, nargs=3, metavar=("TRAIN", "VAL", "TEST"),
                       default=tuple(defaults.stride(s) for s in SPLIT_ORDER),
                       help="render every N-th frame of each split's walks")
    synth.add_argument("--resolution", type=_resolution, default=(defaults.width, defaults.height), help="WIDTHxHEIGHT")
    synth.add_argument("--seed", type=int, default=defaults.seed,
                       help="trajectory seed (scenes are fixed by definition)")
    synth.add_argument("--splits", choices=(*SPLIT_ORDER, "all"), default=defaults.splits,
                       help="which splits to render; --splits test --seed N makes held-out data")
    synth.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    synth.set_defaults(handler=_synth)

    index = sub.add_parser(
        "index",
        help="write the reference CSV labels and the scene list of a 7Scenes-layout folder",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    index.add_argument("dataset_dir", type=Path, help="folder with SCENE/seq-XX/ and split files")
    index.add_argument("--overwrite", action="store_true", help="rewrite existing label files")
    index.set_defaults(handler=_index)

    combine = sub.add_parser(
        "combine",
        help="a dataset with the training walks of others added (same scenes and intrinsics), indexed",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    combine.add_argument("base", type=Path, help="dataset whose training, validation and test walks are kept")
    combine.add_argument("extra", type=Path, nargs="+", help="datasets whose training walks are added")
    combine.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    combine.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    combine.set_defaults(handler=_combine)

    cover = sub.add_parser(
        "coverage",
        help="chance, oracle nearest view and coverage of a dataset's val/test frames by its training frames",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    cover.add_argument("dataset_dir", type=Path, help="indexed dataset folder (labels/*.csv)")
    cover.add_argument("--against", type=Path, default=None,
                       help="score against this folder's training frames (e.g. a held-out --splits test render)")
    cover.add_argument("--out", type=Path, default=None, help="output folder (default: DATASET_DIR/coverage)")
    cover.add_argument("--no-plots", action="store_true", help="skip the top-view PNGs")
    cover.set_defaults(handler=_coverage)

    scene_map = sub.add_parser(
        "map",
        help="add the scenes' top-down map (from DATASET_DIR/labels/train.csv) to an existing model bundle",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    scene_map.add_argument("dataset_dir", type=Path, help="the indexed dataset the bundle was trained on")
    scene_map.add_argument("--bundle", type=Path, required=True, help="bundle folder to add scene_map.json to")
    scene_map.add_argument("--overwrite", action="store_true", help="replace the bundle's scene map")
    scene_map.set_defaults(handler=_map)

    references = sub.add_parser(
        "references",
        help="add reference views (keyframes of DATASET_DIR's training split: SIFT features lifted by depth) to an "
        "existing model bundle, for refinement by matching",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    references.add_argument("dataset_dir", type=Path, help="indexed dataset with depth PNGs and intrinsics.json")
    references.add_argument("--bundle", type=Path, required=True, help="bundle folder to add reference_views.npz to")
    keyframes = KeyframeConfig()
    references.add_argument("--spacing-m", type=float, default=keyframes.spacing_m,
                            help="a frame within this distance and --spacing-deg of a keyframe is skipped")
    references.add_argument("--spacing-deg", type=float, default=keyframes.spacing_deg)
    references.add_argument("--features", type=int, default=keyframes.features, help="SIFT keypoints per keyframe")
    references.add_argument("--descriptor-dims", type=int, choices=range(1, DESCRIPTOR_BYTES + 1),
                            default=keyframes.descriptor_dims, metavar="1..128",
                            help="principal components kept per SIFT descriptor, a byte each (128: SIFT as it is)")
    references.add_argument("--contrast-threshold", type=float, default=keyframes.contrast_threshold,
                            help="SIFT's contrast threshold, for the keyframes and the queries (OpenCV's default: 0.04)")
    references.add_argument("--subset", type=fraction, default=keyframes.subset,
                            help="draw from this fraction of each scene's training frames (as larpose train --subset)")
    references.add_argument("--seed", type=int, default=keyframes.seed, help="the subset's seed (as larpose train's)")
    references.add_argument("--overwrite", action="store_true", help="replace the bundle's reference views")
    references.set_defaults(handler=_references)


def _synth(args: argparse.Namespace) -> int:
    from larpose.synth.render import main

    config = SynthConfig(
        scenes=tuple(args.scenes) if args.scenes else None,
        train_sequences=args.sequences[0],
        val_sequences=args.sequences[1],
        test_sequences=args.sequences[2],
        frames_per_sequence=args.frames,
        train_stride=args.strides[0],
        val_stride=args.strides[1],
        test_stride=args.strides[2],
        width=args.resolution[0],
        height=args.resolution[1],
        seed=args.seed,
        splits=args.splits,
    )
    out = main(config, out_dir=args.out, overwrite=args.overwrite)
    print(out)
    return 0


def _index(args: argparse.Namespace) -> int:
    from larpose.data.index import main

    out = main(args.dataset_dir, overwrite=args.overwrite)
    print(out)
    return 0


def _combine(args: argparse.Namespace) -> int:
    from larpose.data.combine import main

    print(main(args.base, args.extra, args.out, overwrite=args.overwrite))
    return 0


def _coverage(args: argparse.Namespace) -> int:
    from larpose.data.coverage import main

    main(args.dataset_dir, against=args.against, out_dir=args.out, plots=not args.no_plots)
    return 0


def _references(args: argparse.Namespace) -> int:
    from larpose.matching import add_reference_views

    config = KeyframeConfig(spacing_m=args.spacing_m, spacing_deg=args.spacing_deg, features=args.features,
                            subset=args.subset, seed=args.seed, descriptor_dims=args.descriptor_dims,
                            contrast_threshold=args.contrast_threshold)
    print(add_reference_views(args.bundle, args.dataset_dir, config, overwrite=args.overwrite))
    return 0


def _map(args: argparse.Namespace) -> int:
    from larpose.data.index import LABELS_DIR
    from larpose.scene_map import add_scene_map

    print(add_scene_map(args.bundle, args.dataset_dir / LABELS_DIR / "train.csv", overwrite=args.overwrite))
    return 0
