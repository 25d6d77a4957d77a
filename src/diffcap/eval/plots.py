"""Pictures of a capture: skeletons beside the truth (GIF), error over time (PNG), the demo's picture."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from diffcap.indices import MEDIAPIPE_INDEX, PARENTS  # noqa: E402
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


# --- the demo's picture: 3D from two sides, the camera image, the error over time ---------------

#: MediaPipe landmark pairs drawn as the detector's skeleton in the image panel (limbs, torso).
_MP_EDGES = tuple(
    (MEDIAPIPE_INDEX[a], MEDIAPIPE_INDEX[b])
    for a, b in (
        ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"),
        ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"),
        ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
        ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
        ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
        ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
    )
)  # fmt: skip


def _bone_path(joints: np.ndarray) -> np.ndarray:
    """(..., 24, D) joints -> (..., 23 * 3, D): each bone parent -> child, NaN between bones
    (one line artist draws the whole skeleton)."""
    bones = [(p, j) for j, p in enumerate(PARENTS) if p >= 0]
    gap = np.full(joints.shape[:-2] + (1, joints.shape[-1]), np.nan)
    parts = []
    for p, j in bones:
        parts += [joints[..., p : p + 1, :], joints[..., j : j + 1, :], gap]
    return np.concatenate(parts, axis=-2)


def _kp_path(kp: np.ndarray, conf_min: float) -> np.ndarray:
    """(..., 33, 3) keypoints -> (..., 12 * 3, 2): the limb edges whose two ends are seen."""
    parts = []
    for a, b in _MP_EDGES:
        seen = (kp[..., a, 2] >= conf_min) & (kp[..., b, 2] >= conf_min)
        seg = np.stack([kp[..., a, :2], kp[..., b, :2], np.full_like(kp[..., a, :2], np.nan)], -2)
        parts.append(np.where(seen[..., None, None], seg, np.nan))
    return np.concatenate(parts, axis=-2)


def project(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3) world points (metres) -> (..., 2) pixels: ``X_cam = R X + t`` (OpenCV), NaN behind
    the camera."""
    xc = points @ np.asarray(R).T + np.asarray(t)
    uv = xc @ np.asarray(K).T
    z = uv[..., 2:3]
    return np.where(z > 1e-6, uv[..., :2] / np.where(z > 1e-6, z, 1.0), np.nan)


def facing_azimuth(joints: np.ndarray) -> float:
    """Matplotlib azimuth (degrees) of a viewer in front of the body's mean facing, for joints
    (N, 24, 3) in the world frame (Y up) as :func:`_draw` plots them (world x, z, y)."""
    lateral = joints[:, 1] - joints[:, 2]  # right hip -> left hip
    fwd = np.cross(lateral, np.array([0.0, 1.0, 0.0])).mean(0)  # left x up: forward (SMPL +Z)
    return float(np.degrees(np.arctan2(fwd[2], fwd[0])))


@dataclass
class CameraPanel:
    """What the camera saw, for :func:`demo_animation`'s image panel (all per frame N)."""

    kp2d: np.ndarray
    """(N, 33, 3) the detector's keypoints: pixel x, pixel y, confidence."""
    K: np.ndarray
    cam_R: np.ndarray
    cam_t: np.ndarray
    image_size: tuple[int, int]
    """Width, height in pixels."""
    skeletons: dict[str, np.ndarray]
    """Name -> (N, 24, 3) world joints (metres) projected with the camera, e.g. the truth and
    the capture (with its own root position)."""
    conf_min: float = 0.5
    """Keypoints below this confidence are drawn as unreliable (occluded, missed)."""
    note: str = ""
    """A line under the panel's title (e.g. how far the camera's calibration is off)."""


def _palette(colors: list[str]) -> Image.Image:
    """A GIF palette holding every colour of the picture exactly: each of ``colors`` blended with
    white in 12 steps (antialiased edges, alpha), and a grey ramp."""
    from matplotlib.colors import to_rgb

    rgb = [np.array(to_rgb(c)) for c in colors + ["black", "tab:green", "tab:red"]]
    entries = [np.full(3, g) for g in np.linspace(0, 1, 40)]
    entries += [c * a + (1 - a) for c in rgb for a in np.linspace(1 / 12, 1, 12)]
    flat = (np.round(np.array(entries[:256]) * 255).astype(np.uint8)).reshape(-1).tolist()
    pal = Image.new("P", (1, 1))
    pal.putpalette(flat + flat[-3:] * (256 - len(flat) // 3))
    return pal


def demo_animation(
    truth: np.ndarray,
    captures: dict[str, np.ndarray],
    errors: dict[str, np.ndarray],
    camera: CameraPanel,
    path: str | Path,
    *,
    fps: float = 60.0,
    every: int = 6,
    title: str = "",
    subtitle: str = "",
    colors: dict[str, str] | None = None,
    shade: np.ndarray | None = None,
    shade_label: str = "",
    still: str | Path | None = None,
    still_frame: int | None = None,
) -> Path:
    """GIF, one figure per drawn frame (every ``every``-th, played in real time): truth and
    captures overlaid in 3D seen from the front and the side of the body (pelvis-centred, world
    orientation, metres, fixed limits), the camera's image with the detector's keypoints over
    the projected skeletons (pixels, zoomed to where the subject goes), and the per-frame MPJPE
    of each capture with a cursor.

    ``truth`` / ``captures``: (N, 24, 3) joints (pelvis-centred); ``errors``: name -> (N,) mm;
    ``shade``: (N,) bool frames to mark (e.g. keypoints occluded). ``still``: also write frame
    ``still_frame`` (default: the middle) as a PNG.
    """
    path = Path(path)
    n = truth.shape[0]
    colors = {"truth": "0.4", **(colors or {})}
    cycle = iter(["tab:blue", "tab:orange", "tab:purple", "tab:brown"])
    for name in list(captures) + list(camera.skeletons) + list(errors):
        if name not in colors:
            colors[name] = next(cycle)
    centred = {"truth": truth - truth[:, :1], **{k: v - v[:, :1] for k, v in captures.items()}}
    paths3d = {k: _bone_path(v) for k, v in centred.items()}
    K, R, t = camera.K, camera.cam_R, camera.cam_t
    paths2d = {k: _bone_path(project(v, K, R, t)) for k, v in camera.skeletons.items()}
    kp_lines = _kp_path(camera.kp2d, camera.conf_min)
    seen = camera.kp2d[..., 2] >= camera.conf_min
    unsure = (camera.kp2d[..., 2] < camera.conf_min) & (camera.kp2d[..., 2] > 0)
    front = facing_azimuth(truth)

    fig = plt.figure(figsize=(12.0, 6.9), dpi=100)
    top = fig.add_gridspec(1, 3, left=0.0, right=0.99, top=0.86, bottom=0.33, wspace=0.04)
    low = fig.add_gridspec(1, 1, left=0.055, right=0.99, top=0.26, bottom=0.075)
    lines3d: list[tuple[object, np.ndarray]] = []
    for col, (view, azim) in enumerate((("front", front), ("side (the body's left)", front + 90.0))):
        ax = fig.add_subplot(top[0, col], projection="3d")
        for name, p in paths3d.items():
            (ln,) = ax.plot(p[0, :, 0], p[0, :, 2], p[0, :, 1], color=colors[name],
                            lw=2.8 if name == "truth" else 1.8, alpha=0.75 if name == "truth" else 1.0,
                            label=name)
            lines3d.append((ln, p))
        ax.set_xlim(-0.8, 0.8)
        ax.set_ylim(-0.8, 0.8)
        ax.set_zlim(-1.05, 1.2)
        ax.set_box_aspect((1.6, 1.6, 2.25), zoom=1.12)
        ax.view_init(elev=8, azim=azim)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(matplotlib.ticker.MultipleLocator(0.5))
            axis.set_tick_params(labelsize=6, pad=-2)
            axis.pane.set_alpha(0.2)
        ax.set_xlabel("x (m)", fontsize=7, labelpad=-8)
        ax.set_ylabel("z (m)", fontsize=7, labelpad=-8)
        ax.set_zlabel("y, up (m)", fontsize=7, labelpad=-8)
        ax.set_title(f"3D, {view}", fontsize=9, y=0.98)
    handles3d = [ln for ln, _ in lines3d[: len(paths3d)]]
    fig.legend(handles3d, [f"{h.get_label()} (3D)" for h in handles3d], loc="upper center",
               ncol=len(handles3d), fontsize=8, bbox_to_anchor=(0.33, 0.925), frameon=False,
               title="pelvis-centred, world orientation", title_fontsize=7)

    ax_img = fig.add_subplot(top[0, 2])
    W, H = camera.image_size
    ax_img.add_patch(plt.Rectangle((0, 0), W, H, fill=False, ec="0.5", lw=1.0, ls="--"))
    lines2d = []
    for name, p in paths2d.items():
        (ln,) = ax_img.plot(p[0, :, 0], p[0, :, 1], color=colors[name], lw=2.4 if name == "truth" else 1.6,
                            alpha=0.7 if name == "truth" else 1.0, label=f"{name}, projected")
        lines2d.append((ln, p))
    (kp_ln,) = ax_img.plot(kp_lines[0, :, 0], kp_lines[0, :, 1], color="tab:green", lw=1.0)
    (kp_ok,) = ax_img.plot([], [], "o", ms=3.5, color="tab:green", label="detector keypoints")
    (kp_bad,) = ax_img.plot([], [], "x", ms=5, mew=1.5, color="tab:red",
                            label=f"keypoints, confidence < {camera.conf_min:g}")
    # Fixed limits over the clip: all the skeletons and keypoints ever reach, with a margin.
    reach = np.concatenate([p.reshape(-1, 2) for p in paths2d.values()] + [camera.kp2d[seen][:, :2]])
    reach = reach[np.isfinite(reach).all(-1)]
    lo, hi = np.percentile(reach, 0.2, axis=0), np.percentile(reach, 99.8, axis=0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.12 + 10
    ax_img.set_xlim(mid[0] - half * 0.95, mid[0] + half * 0.95)
    ax_img.set_ylim(mid[1] + half, mid[1] - half)
    ax_img.set_aspect("equal")
    ax_img.tick_params(labelsize=6)
    ax_img.set_xlabel("image x (px)", fontsize=7, labelpad=1)
    ax_img.set_ylabel("image y (px)", fontsize=7, labelpad=1)
    ax_img.set_title(f"camera image, {W}x{H} px (zoomed)" + (f"\n{camera.note}" if camera.note else ""),
                     fontsize=9 if not camera.note else 8)
    ax_img.legend(fontsize=6.5, loc="lower right", framealpha=0.85)

    ax_err = fig.add_subplot(low[0, 0])
    ts = np.arange(n) / fps
    for name, e in errors.items():
        ax_err.plot(ts, e, lw=1.1, color=colors[name], label=f"{name} (mean {e.mean():.0f} mm)")
    if shade is not None and shade.any():
        ax_err.fill_between(ts, 0, 1, where=shade, transform=ax_err.get_xaxis_transform(),
                            color="0.88", label=shade_label, step="mid")
    cursor = ax_err.axvline(0.0, color="k", lw=1.0)
    ax_err.set_xlim(0, ts[-1])
    ax_err.set_ylim(0, max(float(np.percentile(np.concatenate(list(errors.values())), 99.5)) * 1.2, 1))
    ax_err.set_xlabel("time (s)", fontsize=8, labelpad=1)
    ax_err.set_ylabel("MPJPE (mm)", fontsize=8)
    ax_err.tick_params(labelsize=7)
    ax_err.grid(alpha=0.3)
    ax_err.legend(fontsize=7, loc="upper right", ncol=len(errors) + 1, framealpha=0.9)
    now = ax_err.text(0.005, 0.95, "", transform=ax_err.transAxes, fontsize=8, va="top",
                      bbox={"fc": "white", "ec": "0.8", "alpha": 0.9, "pad": 2})
    head = fig.text(0.5, 0.99, "", ha="center", va="top", fontsize=10.5)
    if subtitle:
        fig.text(0.5, 0.955, subtitle, ha="center", va="top", fontsize=8, color="0.25")

    def show(f: int) -> Image.Image:
        for ln, p in lines3d:
            ln.set_data_3d(p[f, :, 0], p[f, :, 2], p[f, :, 1])
        for ln, p in lines2d:
            ln.set_data(p[f, :, 0], p[f, :, 1])
        kp_ln.set_data(kp_lines[f, :, 0], kp_lines[f, :, 1])
        kp_ok.set_data(camera.kp2d[f, seen[f], 0], camera.kp2d[f, seen[f], 1])
        kp_bad.set_data(camera.kp2d[f, unsure[f], 0], camera.kp2d[f, unsure[f], 1])
        cursor.set_xdata([f / fps, f / fps])
        now.set_text(f"t = {f / fps:4.1f} s   "
                     + "   ".join(f"{k}: {e[f]:.0f} mm" for k, e in errors.items()))
        head.set_text(f"{title}   t = {f / fps:4.1f} s" if title else f"t = {f / fps:4.1f} s")
        fig.canvas.draw()
        img = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
        return img.quantize(palette=palette, dither=Image.Dither.NONE)

    palette = _palette(list(colors.values()) + ["0.88", "0.8", "0.5"])
    images = [show(f) for f in range(0, n, every)]
    if still is not None:
        show(n // 2 if still_frame is None else int(still_frame)).save(still, optimize=True)
    plt.close(fig)
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 * every / fps),
                   loop=0)
    return path
