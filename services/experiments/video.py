"""Videos of a policy: deterministic episodes rendered offscreen by MuJoCo into an MP4, the return drawn on it.

    render_video(policy, "Hopper-v5", "hopper.mp4", episodes=3, seed=10000)

Rendering is MuJoCo's offscreen renderer (gymnasium ``render_mode="rgb_array"``) through ``MUJOCO_GL``
(default ``egl``: Mesa's EGL, Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri, installed by
``scripts/setup.sh --video``; ``osmesa`` with libosmesa6 works too, slower). MUJOCO_GL is read when mujoco is
first imported, so callers set it before that (the `spf video` command does). Frames go to the ffmpeg binary
that the imageio-ffmpeg wheel ships (H.264, yuv420p), so no system ffmpeg is needed.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

DEFAULT_GL = "egl"
SETUP_HINT = ("run `bash scripts/setup.sh --video` (Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri for "
              "MUJOCO_GL=egl), or install libosmesa6 and set MUJOCO_GL=osmesa")


class VideoError(RuntimeError):
    """The video cannot be made (no offscreen GL, no ffmpeg, a task that cannot render)."""


@dataclass
class VideoResult:
    path: Path
    frames: int
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    gl: str = ""


def use_offscreen_gl() -> str:
    """Select MuJoCo's offscreen backend (MUJOCO_GL, default egl) before mujoco is imported; returns it."""
    os.environ.setdefault("MUJOCO_GL", DEFAULT_GL)
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def make_render_env(env_id: str, width: int, height: int):
    """The task with rgb_array rendering at width x height (actions rescaled to [-1, 1] as in training)."""
    from spf_core.envs import make_env

    try:
        return make_env(env_id, render_mode="rgb_array", width=width, height=height)
    except TypeError:  # not a MuJoCo env: it has no width/height arguments
        return make_env(env_id, render_mode="rgb_array")


def draw_caption(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """``frame`` with ``lines`` of text in white on a dark band at the top."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(image)
    size = max(9, image.height // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        font = ImageFont.load_default()
    draw.rectangle((0, 0, image.width, len(lines) * (size + 3) + 6), fill=(0, 0, 0))
    for i, line in enumerate(lines):
        draw.text((6, 3 + i * (size + 3)), line, fill=(255, 255, 255), font=font)
    return np.asarray(image)


class Mp4Sink:
    """Frames into an MP4 through the ffmpeg of imageio-ffmpeg (H.264, yuv420p), opened at the first frame,
    whose size it takes."""

    def __init__(self, write_frames: Callable, path: Path, fps: int) -> None:
        self.write_frames, self.path, self.fps = write_frames, path, fps
        self.writer = None
        self.frames = 0

    def send(self, frame: np.ndarray) -> None:
        if self.writer is None:
            h, w = frame.shape[:2]
            self.writer = self.write_frames(str(self.path), (w, h), fps=self.fps, codec="libx264", pix_fmt_in="rgb24",
                                            pix_fmt_out="yuv420p", macro_block_size=2, quality=7)
            self.writer.send(None)
        self.writer.send(np.ascontiguousarray(frame).tobytes())
        self.frames += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def render_video(act: Callable[[np.ndarray], tuple[np.ndarray, float]], env_id: str, out: str | Path, *,
                 episodes: int = 3, seed: int = 10_000, max_steps: int = 1000, fps: int = 30,
                 width: int = 480, height: int = 320, title: str = "", still: str | Path | None = None) -> VideoResult:
    """Render ``episodes`` episodes (env seeds seed, seed+1, ...) of the act function into ``out`` (MP4).

    Each episode gives one frame after reset and one per step (at most ``max_steps`` steps), captioned
    with the episode, step and return so far. ``still``: also save the last frame of the first episode as PNG.
    """
    gl = use_offscreen_gl()
    try:
        import imageio_ffmpeg
    except ImportError as error:
        raise VideoError("spf video needs imageio-ffmpeg (pip install 'spf[video]')") from error
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    env = make_render_env(env_id, width, height)
    result = VideoResult(out, 0, gl=gl)
    sink = Mp4Sink(imageio_ffmpeg.write_frames, out, fps)
    try:
        for i in range(episodes):
            ret, t, last = record_episode(env, act, sink, gl, seed + i, max_steps, title,
                                          f"episode {i + 1}/{episodes}")
            if still is not None and i == 0:
                save_still(last, still)
            result.returns.append(ret)
            result.lengths.append(t)
    finally:
        env.close()
        sink.close()
    result.frames = sink.frames
    return result


def record_episode(env, act: Callable, sink: Mp4Sink, gl: str, seed: int, max_steps: int, title: str,
                   episode: str) -> tuple[float, int, np.ndarray]:
    """One episode into ``sink``, a captioned frame after reset and one per step; returns its return, its
    length and its last captioned frame."""
    obs, _ = env.reset(seed=seed)
    ret, t, done = 0.0, 0, False
    while True:
        stats = f"{episode}  step {t}  return {ret:.1f}"
        captioned = draw_caption(_render(env, gl), [title, stats] if title else [stats])
        sink.send(captioned)
        if done or t >= max_steps:
            return ret, t, captioned
        action, _ = act(np.asarray(obs, np.float32))
        obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1.0, 1.0))
        ret += float(reward)
        t += 1
        done = terminated or truncated


def save_still(frame: np.ndarray, path: str | Path) -> None:
    from PIL import Image

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(path)


def _render(env, gl: str) -> np.ndarray:
    import gymnasium as gym

    try:
        frame = env.render()
    except gym.error.DependencyNotInstalled as error:  # a non-MuJoCo task with its own renderer (pygame)
        raise VideoError(f"{env.spec.id if env.spec else 'the env'} cannot render here: {error}") from error
    except Exception as error:  # noqa: BLE001 - GL context failures come as many types (mujoco.FatalError, ...)
        raise VideoError(f"MuJoCo offscreen rendering failed with MUJOCO_GL={gl} ({type(error).__name__}: {error}); "
                         f"{SETUP_HINT}") from error
    if frame is None or np.asarray(frame).ndim != 3:
        raise VideoError(f"{env.spec.id if env.spec else 'the env'} rendered no RGB frame; {SETUP_HINT}")
    return np.asarray(frame, np.uint8)
