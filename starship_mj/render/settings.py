"""How a video is rendered: the cameras, the quality levels and :class:`RenderSettings`."""

from __future__ import annotations

from dataclasses import dataclass

CAMERAS: tuple[str, ...] = ("tracking", "wide", "pad", "split")
"""Camera choices: the three MJCF cameras, and ``split`` (tracking left, wide right)."""


@dataclass(frozen=True)
class QualityPreset:
    """Render and encode settings of one quality level.

    Attributes
    ----------
    msaa_samples : int
        Multisample anti-aliasing samples of the off-screen buffer (``model.vis.quality.offsamples``).
    shadows : bool
        Shadow mapping from the sun light.
    shadow_size : int
        Shadow map size, pixels.
    reflections : bool
        Mirror reflections on reflective materials (the ground gets ``reflectance`` 0.15).
    x264_preset : str
        libx264 speed preset.
    crf : int
        libx264 constant-rate factor (lower = better, 18 is visually lossless).
    render_scale : float
        GL renders at this fraction of the output size and the frame is upscaled (bilinear)
        before the HUD is drawn; llvmpipe's cost is per pixel, so 0.5 is about 3x faster.
    scale_in_encoder : bool
        With ``render_scale < 1``: draw the HUD at the GL size and let ffmpeg's (C, SIMD) scaler
        upscale the finished frame, instead of Pillow in this process (~12 ms a 720p frame).
        The poster is still composed at full size.
    """

    msaa_samples: int
    shadows: bool
    shadow_size: int
    reflections: bool
    x264_preset: str
    crf: int
    render_scale: float = 1.0
    scale_in_encoder: bool = False


QUALITY: dict[str, QualityPreset] = {
    "fast": QualityPreset(
        0, False, 1024, False, "ultrafast", 24, render_scale=0.5, scale_in_encoder=True
    ),
    "default": QualityPreset(
        0, False, 2048, False, "superfast", 21, render_scale=0.75, scale_in_encoder=True
    ),
    "high": QualityPreset(8, True, 4096, True, "medium", 18),
}
"""Quality levels. ``default`` is the one the CLI uses; bench/render_speed.py measures all three."""


@dataclass(frozen=True)
class RenderSettings:
    """How to render a flight.

    Attributes
    ----------
    camera : {"tracking", "wide", "pad", "split"}
        Follow the vehicle (default), fixed view of the whole descent, low view near the pad, or
        tracking and wide side by side.
    width, height : int
        Frame size, pixels; both must be even (yuv420p), at most 1920 x 1080 unless the model's
        off-screen buffer is larger.
    fps : float
        Requested frame rate; the effective rate keeps frame times on the timestep grid
        (see :func:`frame_times`).
    quality : {"fast", "default", "high"}
        See :data:`QUALITY`.
    gl : {"egl", "osmesa"}, optional
        Force a GL backend instead of probing EGL then OSMesa.
    progress : bool
        Show a tqdm progress bar (frames/s) on stderr.
    hold_s : float
        Seconds of still frames appended after the last sample.
    title : str, optional
        Caption shown in the top-right corner (default: the camera name).
    """

    camera: str = "tracking"
    width: int = 1280
    height: int = 720
    fps: float = 30.0
    quality: str = "default"
    gl: str | None = None
    progress: bool = True
    hold_s: float = 1.0
    title: str | None = None

    def check(self) -> None:
        """Raise ValueError for a bad camera, quality, size or fps."""
        if self.camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}; got {self.camera!r}")
        if self.quality not in QUALITY:
            raise ValueError(f"quality must be one of {', '.join(QUALITY)}; got {self.quality!r}")
        w, h = self.width, self.height
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise ValueError(f"width and height must be positive and even; got {w}x{h}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive; got {self.fps}")

    @property
    def preset(self) -> QualityPreset:
        """The quality level's render and encode settings."""
        return QUALITY[self.quality]

    @property
    def gl_size(self) -> tuple[int, int]:
        """GL render size: the output size times the preset's render scale, kept even."""
        scale = self.preset.render_scale
        return (
            max(2, 2 * round(self.width * scale / 2)),
            max(2, 2 * round(self.height * scale / 2)),
        )

    @property
    def encoder_scales(self) -> bool:
        """True when frames go to ffmpeg at GL size and ffmpeg upscales them."""
        return self.preset.scale_in_encoder and self.gl_size != (self.width, self.height)
