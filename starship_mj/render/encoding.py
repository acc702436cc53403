"""Frames into the video: the streaming H.264 writer and the background thread that flips each
frame, draws the HUD on it, saves the poster and encodes it (:class:`Finisher`)."""

from __future__ import annotations

import pathlib
import queue
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from starship_mj.hud import Hud, HudState
from starship_mj.render.settings import QualityPreset


@dataclass(frozen=True)
class FrameSink:
    """Where finished frames go: the encoder, the progress bar and the poster.

    ``hud`` draws on the frames as encoded; ``poster_hud`` is set when they go to the encoder at
    GL size (ffmpeg upscales them): the poster then gets its own full-size composition.
    """

    writer: Any
    bar: Any
    hud: Hud
    poster: pathlib.Path
    poster_k: int
    n_hold: int
    size: tuple[int, int]  # output (width, height)
    poster_hud: Hud | None = None


class Finisher:
    """Background thread: flip, HUD, poster and encode, overlapped with GL rendering.

    A bounded queue keeps memory constant (at most ``depth`` frames in flight). The ffmpeg pipe
    write and most Pillow/NumPy work release the GIL, so on two cores this overlaps with
    ``mjr_render``/``mjr_readPixels`` in the main thread.
    """

    def __init__(self, sink: FrameSink, depth: int = 3) -> None:
        self.size = sink.size
        self.writer, self.hud, self.bar = sink.writer, sink.hud, sink.bar
        self.poster_hud = sink.poster_hud
        self.poster, self.poster_k, self.n_hold = sink.poster, sink.poster_k, sink.n_hold
        self.queue: queue.Queue[tuple[int, np.ndarray, HudState] | None] = queue.Queue(depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="render-finisher", daemon=True)
        self.thread.start()

    def put(self, k: int, rgb: np.ndarray, state: HudState) -> None:
        """Hand over frame ``k`` (bottom-up rows, as read from GL)."""
        while True:
            if self.error is not None:
                raise RuntimeError("frame encoding failed") from self.error
            try:
                self.queue.put((k, rgb, state), timeout=0.5)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        from PIL import Image

        frame = None
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    break
                k, rgb, state = item
                frame = np.ascontiguousarray(rgb[::-1])
                if self.poster_hud is not None:
                    if k == self.poster_k:
                        full = np.array(
                            Image.fromarray(frame).resize(self.size, Image.Resampling.BILINEAR)
                        )
                        self.poster_hud.draw(full, state)
                        Image.fromarray(full).save(self.poster)
                    self.hud.draw(frame, state)
                    self.writer.append_data(frame)
                    self.bar.update(1)
                    continue
                if frame.shape[:2] != self.size[::-1]:
                    frame = np.array(
                        Image.fromarray(frame).resize(self.size, Image.Resampling.BILINEAR)
                    )
                self.hud.draw(frame, state)
                self.writer.append_data(frame)
                if k == self.poster_k:
                    Image.fromarray(frame).save(self.poster)
                self.bar.update(1)
            if frame is not None:
                for _ in range(self.n_hold):
                    self.writer.append_data(frame)
                    self.bar.update(1)
            self.writer.close()
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            self.error = exc
            while True:  # drain so the producer never blocks
                try:
                    if self.queue.get_nowait() is None:
                        break
                except queue.Empty:
                    break

    def finish(self) -> None:
        """Flush, close the writer and join; re-raise a worker error."""
        if self.thread.is_alive():
            while self.thread.is_alive():
                try:
                    self.queue.put(None, timeout=0.5)
                    break
                except queue.Full:
                    continue
            self.thread.join()
        if self.error is not None:
            raise RuntimeError(f"frame encoding failed: {self.error}") from self.error


def open_writer(
    path: pathlib.Path, fps: float, preset: QualityPreset, scale_to: tuple[int, int] | None = None
) -> Any:
    """Streaming H.264 writer; ``scale_to`` = (width, height) makes ffmpeg upscale the frames."""
    import imageio.v2 as imageio

    scale = [] if scale_to is None else ["-vf", f"scale={scale_to[0]}:{scale_to[1]}:flags=bilinear"]

    return imageio.get_writer(
        str(path),
        format="FFMPEG",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,
        quality=None,
        ffmpeg_log_level="error",
        ffmpeg_params=[
            "-preset",
            preset.x264_preset,
            "-crf",
            str(preset.crf),
            "-movflags",
            "+faststart",
            *scale,
        ],
    )


def close_quietly(writer: Any) -> None:
    """Close a writer on the way out (a no-op once the finisher closed it); keep the first error."""
    try:
        writer.close()
    except Exception:  # noqa: BLE001 - already failing, or already closed
        pass
