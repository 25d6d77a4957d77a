"""Pictures of a capture: the captured skeleton beside the truth (GIF), error over time (PNG)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from diffcap.indices import PARENTS  # noqa: E402
from diffcap.io.export import load_capture  # noqa: E402


def _draw(ax, joints: np.ndarray, color: str, label: str) -> None:
    for j, p in enumerate(PARENTS):
        if p >= 0:
            seg = joints[[p, j]]
            ax.plot(seg[:, 0], seg[:, 2], seg[:, 1], color=color, lw=2)
    ax.plot([], [], color=color, label=label)


def skeleton_animation(
    panels: dict[str, np.ndarray],
    truth: np.ndarray | None,
    path: str | Path,
    fps: float = 60.0,
    every: int = 4,
    size_px: int = 320,
) -> Path:
    """GIF: one panel per method (N, 24, 3) with the truth (if given) drawn beside it in grey.

    Joints are pelvis-centred, world-oriented, metres (Y up is drawn up).
    """
    path = Path(path)
    frames = []
    n = next(iter(panels.values())).shape[0]
    fig = plt.figure(figsize=(size_px * len(panels) / 100, size_px / 100), dpi=100)
    for t in range(0, n, every):
        fig.clf()
        for k, (name, joints) in enumerate(panels.items()):
            ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
            pr = joints[t] - joints[t, :1]
            if truth is not None:
                _draw(ax, truth[t] - truth[t, :1], "0.55", "truth")
                pr = pr + np.array([0.9, 0, 0])
            _draw(ax, pr, "tab:blue", name)
            ax.set_xlim(-0.6, 1.5)
            ax.set_ylim(-1.0, 1.0)
            ax.set_zlim(-1.1, 0.9)
            ax.set_box_aspect((2.1, 2.0, 2.0))
            ax.view_init(elev=10, azim=-75)
            ax.set_axis_off()
            ax.set_title(f"{name}  t={t / fps:.1f}s", fontsize=8)
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        frames.append(Image.fromarray(img))
    plt.close(fig)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 * every / fps),
                   loop=0, optimize=True)
    return path


def skeleton_filmstrip(joints: np.ndarray, path: str | Path, fps: float = 60.0, panels: int = 8,
                       title: str = "", trans: np.ndarray | None = None) -> Path:
    """PNG: ``panels`` evenly spaced frames of a capture side by side (world joints, metres, Y up),
    each pelvis-centred, plus (if given) the root path seen from above."""
    path = Path(path)
    n = joints.shape[0]
    idx = np.linspace(0, n - 1, panels).round().astype(int)
    cols = panels + (trans is not None)
    fig = plt.figure(figsize=(1.6 * cols, 3.0), dpi=110)
    for k, t in enumerate(idx):
        ax = fig.add_subplot(1, cols, k + 1, projection="3d")
        _draw(ax, joints[t] - joints[t, :1], "tab:blue", "")
        ax.set_xlim(-0.55, 0.55)
        ax.set_ylim(-0.55, 0.55)
        ax.set_zlim(-1.0, 0.8)
        ax.set_box_aspect((1.1, 1.1, 1.7), zoom=1.35)
        ax.view_init(elev=10, azim=-75)
        ax.set_axis_off()
        ax.set_title(f"t={t / fps:.1f}s", fontsize=8)
    if trans is not None:
        ax = fig.add_subplot(1, cols, cols)
        ax.plot(trans[:, 0], trans[:, 2], lw=1.2)
        ax.plot(trans[:1, 0], trans[:1, 2], "o", ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("root path (x, z) m", fontsize=8)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def error_plot(errors: dict[str, np.ndarray], path: str | Path, fps: float = 60.0,
               shade: np.ndarray | None = None, shade_label: str = "") -> Path:
    """PNG of per-frame MPJPE (mm) per method; ``shade`` (N,) bool marks frames (e.g. camera lost)."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8, 3), dpi=110)
    for name, e in errors.items():
        t = np.arange(len(e)) / fps
        ax.plot(t, e, lw=1.2, label=f"{name} (mean {e.mean():.1f} mm)")
    if shade is not None and shade.any():
        t = np.arange(len(shade)) / fps
        ax.fill_between(t, 0, 1, where=shade, transform=ax.get_xaxis_transform(), color="0.85",
                        label=shade_label, step="mid")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("MPJPE (mm)")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class RenderConfig:
    """``diffcap render``: a capture animated as a GIF."""

    capture: str
    """A diffcap-capture .npz."""
    out: str
    """Output .gif."""
    every: int = 4
    """Draw every k-th frame."""


def render_capture(cfg: RenderConfig) -> Path:
    """The animation of ``cfg.capture``'s skeleton, written to ``cfg.out``."""
    z = load_capture(cfg.capture)
    out = skeleton_animation({Path(cfg.capture).stem: z["joints"]}, None, cfg.out, fps=float(z["fps"]),
                             every=cfg.every)
    print(f"wrote {out}")
    return out
