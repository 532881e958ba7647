"""``--record out.gif|out.mp4``: one deterministic episode as footage with the agents' outputs drawn on.

Each video frame is one decision step: left, the tracker camera (what the agents saw), upscaled with
nearest-neighbour so pixels stay honest, with the true target bbox (green), the detection agent's
bbox (red) and the movement agent's centre (yellow cross); right, the env's chase view
(``render_mode="rgb_array"``) at the same height; below, a text strip with the navigation action,
the obstacle agent's distance against the LIDAR truth, IoU and the cumulative reward so far.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from csaot_dist.config import Config
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.rewards import iou
from csaot_dist.evaluate.episodes import EvalError, StepView, run_episode
from csaot_dist.evaluate.tables import EpisodeResult
from csaot_dist.runtime.method_env import MethodEnv

CAMERA_HEIGHT = 256  # px of the upscaled camera view; small frames (64–84 px) are unreadable otherwise
STRIP_HEIGHT = 64
FONT_SIZE = 13
TRUE_COLOUR, PRED_COLOUR, CENTRE_COLOUR = (40, 220, 60), (240, 50, 50), (255, 220, 0)


@dataclass(frozen=True)
class RecordingInfo:
    path: Path
    frames: int
    size: tuple[int, int]  # (height, width) of every frame
    episode: EpisodeResult


def check_writer(path: str | Path) -> None:
    """Fail before any work if ``path`` cannot be written: unknown format, or mp4 without ffmpeg."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise EvalError(f"--record {path}: the file must end in .gif or .mp4")
    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise EvalError(
            f"--record {path}: writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
            "or record a .gif, which needs nothing extra"
        )


def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=FONT_SIZE)


def _box_px(box: np.ndarray, w: int, h: int) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = (float(v) for v in box)
    return min(x0, x1) * w, min(y0, y1) * h, max(x0, x1) * w, max(y0, y1) * h


def compose_frame(view: StepView, chase: np.ndarray, lidar_range: float) -> np.ndarray:
    """One annotated video frame (uint8 H×W×3) for ``view``; ``chase`` is the env's rgb render."""
    font = _font()
    frame = np.asarray(view.obs["frame"], np.uint8)
    scale = max(1, math.ceil(CAMERA_HEIGHT / frame.shape[0]))
    cam = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.Resampling.NEAREST)
    cw, ch = cam.size
    draw = ImageDraw.Draw(cam)
    acts, info = view.actions, view.info
    if bool(info["target_visible"]):
        draw.rectangle(_box_px(np.asarray(info["target_bbox"]), cw, ch), outline=TRUE_COLOUR, width=2)
    if "detection" in acts:
        draw.rectangle(_box_px(acts["detection"], cw, ch), outline=PRED_COLOUR, width=2)
    if "movement" in acts:
        cx, cy = float(acts["movement"][0]) * cw, float(acts["movement"][1]) * ch
        draw.line([(cx - 8, cy), (cx + 8, cy)], fill=CENTRE_COLOUR, width=2)
        draw.line([(cx, cy - 8), (cx, cy + 8)], fill=CENTRE_COLOUR, width=2)
    draw.text((4, 2), "camera", fill=(255, 255, 255), font=font, stroke_width=2, stroke_fill=(0, 0, 0))

    chase_img = Image.fromarray(np.asarray(chase, np.uint8)[..., :3])
    chase_img = chase_img.resize(
        (max(1, round(chase_img.width * ch / chase_img.height)), ch), Image.Resampling.BILINEAR
    )
    ImageDraw.Draw(chase_img).text(
        (4, 2), "chase view", fill=(255, 255, 255), font=font, stroke_width=2, stroke_fill=(0, 0, 0)
    )

    # Even sizes (multiples of 16) keep mp4 encoders from rescaling the frame.
    width = -(-(cw + chase_img.width) // 16) * 16
    height = -(-(ch + STRIP_HEIGHT) // 16) * 16
    canvas = Image.new("RGB", (width, height), (20, 20, 20))
    canvas.paste(cam, (0, 0))
    canvas.paste(chase_img, (cw, 0))
    acc, steer = (float(v) for v in acts["navigation"][:2])
    lines = [f"step {view.t}   CR {view.cumulative_reward:+.1f}   acceleration {acc:+.3f}   steering {steer:+.3f}"]
    truth_d = float(info["obstacle_distance"])
    if "obstacle" in acts:
        lines.append(
            f"obstacle distance: predicted {float(acts['obstacle'][0]):.1f} m, true {truth_d:.1f} m "
            f"(range {lidar_range:.0f} m)"
        )
    else:
        lines.append(f"obstacle distance (true) {truth_d:.1f} m")
    legend = "true bbox (green)"
    if "detection" in acts:
        score = iou(acts["detection"], info["target_bbox"]) if bool(info["target_visible"]) else float("nan")
        legend += f"   predicted bbox (red), IoU {score:.2f}   predicted centre (yellow)"
    lines.append(legend if bool(info["target_visible"]) else legend + "   — target not visible")
    draw = ImageDraw.Draw(canvas)
    for i, text in enumerate(lines):
        draw.text((6, ch + 4 + i * (FONT_SIZE + 6)), text, fill=(235, 235, 235), font=font)
    return np.asarray(canvas)


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), plugin="FFMPEG", fps=fps)


def record_episode(
    policy: Any, cfg: Config, spec: MapSpec, seed: int, out: str | Path, fps: float = 4.0
) -> RecordingInfo:
    """Run one deterministic episode on ``spec`` with rendering and write it to ``out`` (.gif/.mp4)."""
    check_writer(out)
    path = Path(out)
    env = MethodEnv(cfg, spec, render_mode="rgb_array")
    frames: list[np.ndarray] = []
    try:
        episode = run_episode(
            policy, env, seed, observer=lambda v: frames.append(compose_frame(v, env.render(), cfg.env.lidar_range))
        )
    finally:
        env.close()
    write_video(path, frames, fps)
    return RecordingInfo(path, len(frames), frames[0].shape[:2], episode)
