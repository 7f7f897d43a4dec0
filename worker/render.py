"""Episodes as videos: checkpoint A plays checkpoint B on one env copy, every step drawn, and the
frames written to a .gif (Pillow) or an .mp4 (imageio with its ffmpeg, `pip install 'pbrl[video]'`).

Seating and sampling are `worker.evaluation.Match`'s: A plays the seat it was trained on, B the
other, actions are sampled from one torch generator seeded by `seed` and the env is reset with the
seed derived from it, so a video is reproducible for a seed. The frames are those of the game's
PettingZoo view in `render_mode="rgb_array"` (`envs.parallel`): one after the reset and one after
every step but an episode's last (the vectorized env has already reset that copy then), so an
episode of T steps gives T frames. `max_steps` cuts each episode short, for a video of Laser Tag's
1000-step episodes that stays small.

Library code: checkpoints come as bytes; `write_video` is the only file this module writes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

import envs
from envs.parallel import VecParallelEnv
from worker.evaluation import Match, check_episodes

VIDEO_SUFFIXES = (".gif", ".mp4")
DEFAULT_FPS = 10.0
GIF_COLOURS = 256
"""the most colours a GIF frame holds; frames with more are quantized (Pillow's median cut)"""


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One episode played and drawn."""

    frames: list[np.ndarray]
    """uint8 (height, width, 3) each"""
    returns: dict[str, float]
    """each seat's undiscounted return, up to where the episode stopped"""
    steps: int
    cut: bool
    """True when `max_steps` stopped it before it ended"""


@dataclasses.dataclass(frozen=True, eq=False)
class Video:
    """What `play` returns: the seats and the episodes."""

    a_side: str
    b_side: str
    episodes: list[Episode]

    @property
    def frames(self) -> list[np.ndarray]:
        return [frame for episode in self.episodes for frame in episode.frames]


def play(env_name: str, a_blob: bytes, b_blob: bytes, episodes: int = 1, seed: int = 0,
         env_options: dict | None = None, max_steps: int | None = None) -> Video:
    """Play A against B for `episodes` episodes of `env_name` on one copy, drawing every step.

    Raises ValueError (a `CheckpointError` for an invalid blob) saying what is wrong with the request.
    """
    check_episodes(episodes)
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
    match = Match(env_name, a_blob, b_blob, num_envs=1, seed=seed, env_options=env_options)
    view = VecParallelEnv(match.env, render_mode="rgb_array", renderer=envs.spec(env_name).renderer)
    played = []
    with torch.no_grad():
        for episode in range(episodes):
            # The first reset seeds the env; later ones continue its generator, as auto-resets do.
            obs, _ = view.reset(seed=match.env_seed if episode == 0 else None)
            frames, steps, returns = [view.render()], 0, {side: 0.0 for side in view.possible_agents}
            while True:
                actions = match.actions({side: obs[side][None] for side in view.possible_agents})
                obs, _, _, _, infos = view.step({side: action[0] for side, action in actions.items()})
                steps += 1
                returns = {side: float(infos[side]["episode_return"][side]) for side in view.possible_agents}
                if not view.agents or steps == max_steps:
                    break
                frames.append(view.render())
            played.append(Episode(frames, {"a": returns[match.a_side], "b": returns[match.b_side]}, steps,
                                  cut=bool(view.agents)))
    return Video(match.a_side, match.b_side, played)


def check_video_path(path: str | Path) -> Path:
    """`path` if a video can be written there: ValueError for a suffix other than .gif or .mp4, and
    for an .mp4 without imageio and imageio-ffmpeg installed (saying what to install)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"cannot write {str(path)!r}: give a file ending in {' or '.join(VIDEO_SUFFIXES)}")
    if suffix == ".mp4":
        try:
            import imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401 -- imageio finds its ffmpeg through it
        except ImportError:
            raise ValueError("writing an .mp4 needs imageio and imageio-ffmpeg: pip install 'pbrl[video]' "
                             "(or write a .gif, which needs nothing more)") from None
    if not path.parent.is_dir():
        raise ValueError(f"cannot write {str(path)!r}: the directory {str(path.parent)!r} does not exist")
    return path


def write_video(frames: list[np.ndarray], path: str | Path, fps: float = DEFAULT_FPS) -> Path:
    """Write `frames` to `path`, a .gif or an .mp4 by its suffix (`check_video_path` says which
    paths cannot be written)."""
    path = check_video_path(path)
    if not frames:
        raise ValueError("no frames to write")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    if path.suffix.lower() == ".gif":
        _write_gif(frames, path, fps)
    else:
        _write_mp4(frames, path, fps)
    return path


def _write_gif(frames: list[np.ndarray], path: Path, fps: float) -> None:
    from PIL import Image

    # One palette of the exact colours for the whole video, when they fit a GIF's 256: the frames
    # keep their colours exactly (Pillow's default RGB-to-palette conversion dithers them).
    packed = [(frame[..., 0].astype(np.uint32) << 16) | (frame[..., 1].astype(np.uint32) << 8) | frame[..., 2]
              for frame in frames]
    colours = np.unique(np.concatenate([np.unique(p) for p in packed]))
    if colours.size <= GIF_COLOURS:
        palette = np.stack([colours >> 16, (colours >> 8) & 255, colours & 255], axis=1).astype(np.uint8)
        images = []
        for p in packed:
            image = Image.fromarray(np.searchsorted(colours, p).astype(np.uint8), mode="P")
            image.putpalette(palette.reshape(-1).tolist())
            images.append(image)
    else:
        images = [Image.fromarray(frame).quantize(GIF_COLOURS, dither=Image.Dither.NONE) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def _write_mp4(frames: list[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v2 as imageio

    # H.264 in yuv420p needs even sides: pad with the edge pixels rather than let ffmpeg rescale.
    height, width = frames[0].shape[:2]
    pad = ((0, height % 2), (0, width % 2), (0, 0))
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1, quality=8) as writer:
        for frame in frames:
            writer.append_data(np.pad(frame, pad, mode="edge"))
