"""Animation of the particles coloured by pressure (MP4 through imageio-ffmpeg's ffmpeg, else GIF)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .atomic import atomic_path  # noqa: E402


def write_animation(frames, out_dir, stem="animation", title="", label="pressure [Pa]", fps=25) -> Path:
    """``frames``: list of (time, points (N,2), scalar (N,), kind (N,) or None). Returns the file written."""
    out_dir = Path(out_dir)
    allpts = np.concatenate([f[1] for f in frames])
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    span = np.maximum(hi - lo, 1e-12)
    vals = np.concatenate([f[2] for f in frames])
    vmax = float(np.percentile(vals, 99.5)) if vals.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    aspect = span[1] / span[0]
    height = round((max(2.5, min(8, 8 * aspect)) + 0.6) * 50) / 50  # even pixel counts for H.264
    fig, ax = plt.subplots(figsize=(8, height), dpi=100)
    ax.set_xlim(lo[0] - 0.02 * span[0], hi[0] + 0.02 * span[0])
    ax.set_ylim(lo[1] - 0.02 * span[1], hi[1] + 0.02 * span[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("vertical [m]")
    npts = max(len(f[1]) for f in frames)
    size = max(0.5, min(20.0, 2.0e4 / npts))
    sc = ax.scatter(frames[0][1][:, 0], frames[0][1][:, 1], c=frames[0][2], s=size, cmap="viridis",
                    vmin=0.0, vmax=vmax, linewidths=0)
    fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    ttl = ax.set_title(title)
    fig.tight_layout()

    # the axes, colour bar and labels are drawn once; each frame restores that background and draws
    # only the particles and the title on it (a full redraw of every frame cost ~0.25 s of the
    # ~0.3 s a frame, 13 s of `make run`'s 51 frames)
    sc.set_visible(False)
    ttl.set_text("")
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    sc.set_visible(True)

    def render(k):
        t, pts, val = frames[k][0], frames[k][1], frames[k][2]
        fig.canvas.restore_region(background)
        sc.set_offsets(pts)
        sc.set_array(val)
        ttl.set_text(f"{title}  t = {t:.3f} s")
        ax.draw_artist(sc)
        ax.draw_artist(ttl)
        return np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])

    try:
        import imageio_ffmpeg

        ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # no usable ffmpeg: GIF
        ffmpeg = None
    if ffmpeg is not None:
        path = out_dir / f"{stem}.mp4"
        w, h = fig.canvas.get_width_height()
        with atomic_path(path) as tmp:
            target = str(tmp) + ".mp4"
            try:
                gen = imageio_ffmpeg.write_frames(target, (w, h), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                                  pix_fmt_out="yuv420p", macro_block_size=2, ffmpeg_log_level="error")
                gen.send(None)
                for k in range(len(frames)):
                    gen.send(render(k))
                gen.close()
                Path(target).replace(tmp)
            finally:
                Path(target).unlink(missing_ok=True)
    else:
        from PIL import Image

        path = out_dir / f"{stem}.gif"
        images = [Image.fromarray(render(k)) for k in range(len(frames))]
        with atomic_path(path) as tmp:
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=1000 / fps, loop=0)
    plt.close(fig)
    return path


def write_snapshots(frames, out_dir, title="", label="pressure [Pa]", panels=4) -> Path:
    """A still picture: ``panels`` frames side by side (first, evenly spaced, last)."""
    out_dir = Path(out_dir)
    picks = sorted({round(k * (len(frames) - 1) / (panels - 1)) for k in range(panels)})
    allpts = np.concatenate([frames[k][1] for k in picks])
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    span = np.maximum(hi - lo, 1e-12)
    vals = np.concatenate([frames[k][2] for k in picks])
    vmax = float(np.percentile(vals, 99.5)) if vals.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    aspect = span[1] / span[0]
    fig, axes = plt.subplots(1, len(picks), figsize=(3.6 * len(picks), 3.6 * min(1.5, aspect) + 0.8), dpi=110,
                             squeeze=False)
    npts = max(len(frames[k][1]) for k in picks)
    size = max(0.3, min(10.0, 1.0e4 / npts))
    sc = None
    for ax, k in zip(axes[0], picks):
        t, pts, val = frames[k][0], frames[k][1], frames[k][2]
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=val, s=size, cmap="viridis", vmin=0, vmax=vmax, linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"t = {t:.3f} s", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.colorbar(sc, ax=axes[0].tolist(), label=label, shrink=0.8)
    fig.suptitle(title)
    path = out_dir / "snapshot.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
