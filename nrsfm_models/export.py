"""Optional views of an exported reconstruction: a CSV, a PNG of a few frames, and a short GIF
or MP4 of the moving skeleton. matplotlib (with Pillow for GIF, ffmpeg for MP4) is optional: what
cannot be written is skipped with a one-line note, and the .npz is always written first."""
from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np

from . import atomic


def note(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def write_csv(path, S: np.ndarray, mask: np.ndarray) -> None:
    """One row per frame and point: frame, point, X, Y, Z, observed (0/1), input units."""
    F, P = mask.shape
    f, p = np.meshgrid(np.arange(F), np.arange(P), indexing="ij")
    lines = ["frame,point,X,Y,Z,observed"]
    lines += [f"{a},{b},{x!r},{y!r},{z!r},{int(o)}" for a, b, (x, y, z), o in
              zip(f.ravel(), p.ravel(), S.reshape(-1, 3).tolist(), mask.ravel())]
    atomic.write_text(path, "\n".join(lines) + "\n")


def _views(plt, n: int):
    fig, axes = plt.subplots(1, 2, figsize=(7, 3.6))
    axes[0].set(xlabel="x (image)", ylabel="y (image)", title="front view (the input's view)")
    axes[1].set(xlabel="depth z", ylabel="y (image)", title="side view (reconstructed depth)")
    for ax in axes:
        ax.invert_yaxis()  # image coordinates: y grows downwards
        ax.set_aspect("equal", adjustable="datalim")
    return fig, axes


def _draw(axes, S_f: np.ndarray, edges, style="-"):
    artists = []
    for ax, (i, j) in zip(axes, ((0, 1), (2, 1))):
        for a, b in edges:
            artists += ax.plot(S_f[[a, b], i], S_f[[a, b], j], style, color="tab:orange", lw=1.2)
        artists.append(ax.scatter(S_f[:, i], S_f[:, j], s=8, color="tab:blue"))
    return artists


def _limits(axes, S: np.ndarray):
    for ax, (i, j) in zip(axes, ((0, 1), (2, 1))):
        x, y = S[..., i][np.isfinite(S[..., i])], S[..., j][np.isfinite(S[..., j])]
        pad = 0.05 * max(np.ptp(x), np.ptp(y), 1e-9)
        ax.set_xlim(x.min() - pad, x.max() + pad)
        ax.set_ylim(y.max() + pad, y.min() - pad)


def write_png(path, S: np.ndarray, edges, frame: int = None) -> bool:
    from .plots import _pyplot, have_matplotlib

    if not have_matplotlib():
        note(f"matplotlib is not installed; {path} not written")
        return False
    plt = _pyplot()
    frame = len(S) // 2 if frame is None else frame
    fig, axes = _views(plt, len(S))
    _limits(axes, S)
    _draw(axes, S[frame], edges)
    fig.suptitle(f"frame {frame} (input units)", fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    atomic.write_bytes(path, buffer.getvalue())
    return True


def write_animation(path, S: np.ndarray, edges, max_frames: int = 120, fps: int = 15) -> bool:
    """A .gif (matplotlib's Pillow writer) or .mp4 (its ffmpeg writer) of at most
    ``max_frames`` evenly spaced frames."""
    from .plots import _pyplot, have_matplotlib

    path = Path(path)
    if not have_matplotlib():
        note(f"matplotlib is not installed; {path} not written")
        return False
    from matplotlib import animation

    plt = _pyplot()
    frames = np.unique(np.linspace(0, len(S) - 1, min(max_frames, len(S))).round().astype(int))
    fig, axes = _views(plt, len(S))
    _limits(axes, S)
    drawn = []

    def update(k):
        for artist in drawn:
            artist.remove()
        drawn[:] = _draw(axes, S[frames[k]], edges)
        fig.suptitle(f"frame {frames[k]}", fontsize=9)
        return drawn

    anim = animation.FuncAnimation(fig, update, frames=len(frames), blit=False)
    writers = {".gif": "pillow", ".mp4": "ffmpeg"}
    writer = writers.get(path.suffix.lower())
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)  # a writer needs the real suffix
    try:
        if writer is None:
            note(f"{path}: animations are .gif or .mp4; not written")
            return False
        if not animation.writers.is_available(writer):
            note(f"{path}: no {writer} writer for matplotlib (install {'pillow' if writer == 'pillow' else 'ffmpeg'}); "
                 "not written")
            return False
        anim.save(tmp, writer=writer, fps=fps, dpi=80)
        tmp.replace(path)
        return True
    except OSError as exc:
        from .errors import OutputError

        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)
