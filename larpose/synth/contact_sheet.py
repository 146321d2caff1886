"""Contact sheets: a PNG per scene with sample frames and a top-down plot of the trajectories.

Written to ``DIR/contact_sheets/<scene>.png``, palette-quantised to stay small (a few hundred KB).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from larpose.errors import MissingExtraError
from larpose.fsio import atomic_write_bytes
from larpose.synth.plan import SequencePlan, SynthConfig
from larpose.synth.scenes import Scene, get_scene

SAMPLE_FRAMES = 8
ARROW_EVERY = 25
OVERHEAD_M = 2.0


def write_contact_sheets(root: Path, config: SynthConfig, plans: list[SequencePlan]) -> list[Path]:
    """One contact sheet per scene of `config` from the frames already written under `root`."""
    paths = []
    for name in config.scene_names():
        scene_plans = [p for p in plans if p.scene == name]
        paths.append(write_contact_sheet(root / "contact_sheets" / f"{name}.png", get_scene(name), root, scene_plans))
    return paths


def write_contact_sheet(path: Path, scene: Scene, root: Path, plans: list[SequencePlan]) -> Path:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Rectangle
    except ImportError:
        raise MissingExtraError("synth", "matplotlib") from None
    frames = [(plan, int(i)) for plan in plans for i in plan.frame_indices]
    picks = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, min(SAMPLE_FRAMES, len(frames)))]

    fig = Figure(figsize=(12.8, 4.4), dpi=80)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 6, width_ratios=[1, 1, 1, 1, 0.08, 1.55], left=0.01, right=0.99, top=0.86,
                            bottom=0.04, wspace=0.05, hspace=0.18)
    for k, (plan, index) in enumerate(picks):
        ax = fig.add_subplot(grid[k // 4, k % 4])
        with Image.open(root / plan.seq_dir / f"frame-{index:06d}.color.png") as image:
            ax.imshow(np.asarray(image.convert("RGB")))
        ax.set_title(f"{plan.split} seq-{plan.sequence:02d} #{index}", fontsize=8)
        ax.set_axis_off()

    ax = fig.add_subplot(grid[:, 5])
    width, depth = scene.size[0], scene.size[1]
    ax.add_patch(Rectangle((0, 0), width, depth, fill=False, lw=1.5, color="black"))
    for box in sorted(scene.boxes, key=lambda b: b.hi[2]):
        corner, w, h = box.lo[:2], box.hi[0] - box.lo[0], box.hi[1] - box.lo[1]
        if box.lo[2] >= OVERHEAD_M:  # signs above head height: outline only
            ax.add_patch(Rectangle(corner, w, h, fill=False, ls="--", lw=0.6, color="#777777"))
        else:
            ax.add_patch(Rectangle(corner, w, h, color="#c9b38a" if box.walkable else "#8c8c8c", alpha=0.6, lw=0))
    colors = {"train": iter(["#1f4e9c", "#2f7bd8", "#5aa0e8", "#8cc2f0", "#3060a0", "#4f8fd0"]),
              "val": iter(["#2e8b57", "#6b8e23", "#3cb371", "#556b2f"]),
              "test": iter(["#c0392b", "#e67e22", "#d35400", "#e74c3c"])}
    labelled = set()
    for plan in plans:
        if plan.split == "train":  # many walks: one faint colour, one legend entry
            color, lw, label = "#5a86c8", 0.6, None if "train" in labelled else "train walks"
            labelled.add("train")
        else:
            color, lw, label = next(colors[plan.split], "#444444"), 1.4, f"{plan.split} seq-{plan.sequence:02d}"
        xy = plan.poses[:, :2, 3]
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=lw, label=label)
        ax.plot(xy[:1, 0], xy[:1, 1], "o", color=color, ms=3)
        if plan.split == "train":
            continue
        stride = int(plan.frame_indices[1] - plan.frame_indices[0]) if len(plan.frame_indices) > 1 else 1
        step = slice(0, None, max(1, ARROW_EVERY // stride))  # an arrow every ARROW_EVERY frames of the walk
        forward = plan.poses[step, :2, 2]
        ax.quiver(xy[step, 0], xy[step, 1], forward[:, 0], forward[:, 1], color=color, angles="xy",
                  scale_units="xy", scale=4.0, width=0.004)
    ax.set_xlim(-0.1, width + 0.1)
    ax.set_ylim(-0.1, depth + 0.1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.legend(fontsize=6, loc="upper right", framealpha=0.8)
    ax.set_title("top view: boxes grey, walkable tan, overhead dashed;\nstart dots, view arrows", fontsize=8)
    fig.suptitle(f"{scene.name}: {scene.description}", fontsize=11, x=0.36, y=0.985)

    raw = io.BytesIO()
    fig.savefig(raw, format="png", metadata={"Software": None})
    with Image.open(raw) as image:
        quantised = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    out = io.BytesIO()
    quantised.save(out, format="PNG", optimize=True)
    return atomic_write_bytes(path, out.getvalue())
