"""A film of one episode, real beside ghost, and the files it is written to: side-by-side frames with labels and a
progress bar (``compose``), GIF (Pillow), MP4 (an ffmpeg executable) and a filmstrip PNG (matplotlib).
``bench.report.film`` records the frames."""
from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Film", "FilmWriteError", "Frame", "STRIP_FRAMES", "compose", "ffmpeg_exe", "strip_indices",
           "write_filmstrip", "write_gif", "write_mp4"]

STRIP_FRAMES = 6


class FilmWriteError(RuntimeError):
    """A film could not be written (no encoder, or the encoder failed); the message says what to do instead."""


@dataclass
class Frame:
    step: int  # actions executed
    plan: int  # index of the plan whose state the ghost shows
    k: int  # actions of that plan executed (the ghost is plan.states[b, k])
    ghost_l2: float | None  # normalised; None when the plan has no state k
    scored: bool  # counted by bench.evaluation (k >= 1)
    real: np.ndarray = field(repr=False)
    ghost: np.ndarray = field(repr=False)


@dataclass
class Film:
    frames: list[Frame]
    record: dict  # run_batch's record of the filmed episode (success, steps, ghost_l2, ...)
    seeds: list[int]
    generator_seed: int
    plans: int
    render_s: float  # rendering and mapping of all frames (real + ghost), GL setup excluded
    setup_s: float  # renderer (GL context) creation
    camera: str

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.render_s / max(len(self.frames), 1)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    if img.shape[1] < 120:  # too small for legible text
        return img
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    box = draw.textbbox((3, 2), text)
    draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(0, 0, 0))
    draw.text((3, 2), text, fill=(255, 255, 255))
    return np.asarray(im)


def compose(frames: list[Frame]) -> list[np.ndarray]:
    """Side-by-side video frames (real | ghost) with a progress bar along the bottom (keeps every frame distinct,
    so GIF writers do not merge identical ones)."""
    out = []
    n = len(frames)
    for i, f in enumerate(frames):
        l2 = "n/a" if f.ghost_l2 is None else f"{f.ghost_l2:.2f}"
        real = _label(f.real, f"real  t={f.step}")
        ghost = _label(f.ghost, f"ghost  plan {f.plan} k={f.k}  L2 {l2}")
        sep = np.full((f.real.shape[0], 2, 3), 255, dtype=np.uint8)
        img = np.concatenate([real, sep, ghost], axis=1)
        bar = np.zeros((3, img.shape[1], 3), dtype=np.uint8)
        bar[:, : max(1, round(img.shape[1] * (i + 1) / n))] = (255, 200, 0)
        out.append(np.concatenate([img, bar], axis=0))
    return out


def ffmpeg_exe() -> str | None:
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError, OSError):
        return None


def write_gif(images: list[np.ndarray], path: Path, fps: float) -> None:
    from PIL import Image

    ims = [Image.fromarray(a) for a in images]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=max(10, round(1000.0 / fps)), loop=0,
                optimize=False, disposal=1)


def write_mp4(images: list[np.ndarray], path: Path, fps: float) -> None:
    exe = ffmpeg_exe()
    if exe is None:
        raise FilmWriteError("--format mp4 needs an ffmpeg encoder (ffmpeg on PATH or imageio-ffmpeg); none is "
                        "installed here: use --format gif")
    h, w = images[0].shape[:2]
    cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps),
           "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p", "-c:v", "libx264", str(path)]
    p = subprocess.run(cmd, input=b"".join(np.ascontiguousarray(a).tobytes() for a in images), capture_output=True)
    if p.returncode != 0:
        raise FilmWriteError(f"ffmpeg failed: {(p.stderr.decode(errors='replace').strip().splitlines() or ['?'])[-1]}; "
                        "use --format gif")


def strip_indices(frames: list[Frame], count: int = STRIP_FRAMES) -> list[int]:
    """Up to `count` frames spread over the film, among those with a ghost where there are enough."""
    pool = [i for i, f in enumerate(frames) if f.ghost_l2 is not None]
    if len(pool) < min(count, len(frames)):
        pool = list(range(len(frames)))
    pick = np.linspace(0, len(pool) - 1, min(count, len(pool)))
    return sorted({pool[int(round(x))] for x in pick})


def write_filmstrip(frames: list[Frame], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = strip_indices(frames)
    h, w = frames[0].real.shape[:2]
    cols = len(idx)
    fig, axes = plt.subplots(2, cols, figsize=(2.2 * cols * w / h, 2 * 2.2 + 0.8), squeeze=False)
    for c, i in enumerate(idx):
        f = frames[i]
        l2 = "n/a" if f.ghost_l2 is None else f"{f.ghost_l2:.3f}"
        for r, img in enumerate((f.real, f.ghost)):
            ax = axes[r][c]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0][c].set_title(f"t = {f.step}", fontsize=9)
        axes[1][c].set_xlabel(f"plan {f.plan}, k = {f.k}\nghost L2 {l2}", fontsize=8)
    axes[0][0].set_ylabel("real", fontsize=9)
    axes[1][0].set_ylabel("ghost (planned)", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
