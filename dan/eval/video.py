"""Frames and videos of evaluated episodes: the robot's camera, the top-down map with the belief
as a heat map, and the action taken. Videos are VP9 in WebM, which browsers, GitHub and notebooks
play: opencv's bundled FFmpeg encodes VP9 but not H.264 (no x264 in its wheels), and its default
MP4 codec, MPEG-4 Part 2, plays almost nowhere."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from dan.errors import DanError
from dan.sim import ACTION_NAMES, state_xyt
from dan.worldgen import HEADING_DXY, World
from dan.worldgen.draw import draw_world

MAP_SCALE = 16          # pixels per cell of the top-down map (19 cells -> 304 px)
PANEL_W = 320           # the camera image drawn this wide (the default 80 x 40 at 4x), aspect kept
FPS = 4


def _heat(belief: np.ndarray) -> np.ndarray:
    """(n, n) cell mass of a (4, n, n) belief, scaled to [0, 1] by its maximum."""
    cell = np.asarray(belief, np.float64).reshape(4, *belief.shape[-2:]).sum(0)
    m = cell.max()
    return cell / m if m > 0 else cell


def frame(world: World, state: int, image: np.ndarray | None, belief: np.ndarray | None, action: int | None,
          t: int, text: str = "") -> np.ndarray:
    """RGB uint8 frame: top-down map (belief heat map over the cells, the robot's true pose as an
    arrow) beside the camera view (when the task has images) and a caption with t and the action."""
    n = world.walls.shape[0]
    top = draw_world(world, scale=MAP_SCALE, legend=False)        # BGR
    H = n * MAP_SCALE
    if belief is not None:
        heat = _heat(belief)
        mask = heat > 0
        colours = cv2.applyColorMap((255 * heat).astype(np.uint8), cv2.COLORMAP_INFERNO)   # (n, n, 3) BGR
        big = cv2.resize(colours, (H, H), interpolation=cv2.INTER_NEAREST)[::-1]          # north up
        bmask = cv2.resize(mask.astype(np.uint8), (H, H), interpolation=cv2.INTER_NEAREST)[::-1].astype(bool)
        top[bmask] = (0.35 * top[bmask] + 0.65 * big[bmask]).astype(np.uint8)
    x, y, th = (int(v) for v in state_xyt(state, n))
    c = (int((x + 0.5) * MAP_SCALE), int((n - y - 0.5) * MAP_SCALE))
    dx, dy = HEADING_DXY[th] * 0.45 * MAP_SCALE
    cv2.arrowedLine(top, c, (int(c[0] + dx), int(c[1] - dy)), (40, 40, 220), 2, tipLength=0.5)
    cv2.circle(top, c, MAP_SCALE // 6, (40, 40, 220), -1)
    right_w = PANEL_W
    panel = np.full((H, right_w, 3), 255, np.uint8)
    cam_h = 0
    if image is not None:
        ih, iw = np.asarray(image).shape[:2]
        cam_h = min(H // 2, max(1, round(right_w * ih / iw)))
        panel[:cam_h] = cv2.resize(np.asarray(image)[..., ::-1], (right_w, cam_h), interpolation=cv2.INTER_NEAREST)
    lines = [f"t = {t}", f"action: {ACTION_NAMES[action] if action is not None else '-'}"] + \
        [s for s in text.split("\n") if s]
    y0 = cam_h + 28
    for i, line in enumerate(lines):
        cv2.putText(panel, line, (10, y0 + 24 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.ascontiguousarray(np.concatenate([top, panel], axis=1)[..., ::-1])


VIDEO_SUFFIX = ".webm"
FOURCC = "vp09"   # VP9 (lower case: the tag FFmpeg's WebM muxer accepts without a warning)


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = FPS) -> None:
    """Encode RGB frames as VP9 WebM and publish atomically (temp file + rename)."""
    if not frames:
        raise DanError("no frames to write")
    path = Path(path)
    if path.suffix != VIDEO_SUFFIX:
        raise DanError(f"video path {path} must end in {VIDEO_SUFFIX} (VP9 in WebM)")
    h, w = frames[0].shape[:2]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=VIDEO_SUFFIX)
    os.close(fd)
    try:
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*FOURCC), fps, (w, h))
        if not writer.isOpened():
            raise DanError("opencv cannot write VP9 WebM here (its FFmpeg backend is missing)")
        for f in frames:
            writer.write(np.ascontiguousarray(f[..., ::-1]))
        writer.release()
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def video_codec(path: Path) -> str | None:
    """The codec ID of a WebM/Matroska file's first video track (e.g. ``V_VP9``), read from its
    header; None if the file is not Matroska. (No ffprobe needed.)"""
    head = Path(path).read_bytes()[:65536]
    if head[:4] != b"\x1a\x45\xdf\xa3":                 # the EBML magic of Matroska/WebM
        return None
    at = head.find(b"\x86")                               # CodecID element id
    while at != -1:
        size = head[at + 1]
        if size & 0x80:                                   # a one-byte EBML length
            name = head[at + 2:at + 2 + (size & 0x7F)]
            if name.startswith((b"V_", b"A_")):
                return name.decode("ascii", "replace")
        at = head.find(b"\x86", at + 1)
    return None
