"""Head-up display drawn with Pillow onto rendered frames: time, altitude, speeds, pitch, throttle,
gimbal, each as a bar (or dial) with its number; in a world beyond the plan also the wind (a row
and an arrow on the attitude dial), the propellant and the commanded gimbal beside the flown one.

The static part of the panel (background, labels, bar frames) is drawn once; each frame only the
bar fills and numbers are drawn, on the panel's own small crop of the frame, so the HUD costs about
a millisecond per 1280x720 frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from starship_mj.scenario import Touchdown, Vehicle

# Colours (RGBA).
_PANEL = (12, 16, 24, 165)
_FRAME = (210, 215, 225, 255)
_TEXT = (240, 242, 246, 255)
_DIM = (160, 168, 180, 255)
_FILL = (70, 190, 255, 255)
_WARN = (255, 150, 60, 255)
_GOOD = (90, 220, 120, 255)
_COMMAND = (255, 90, 200, 255)  # the controller's gimbal command, beside the flown gimbal
_WIND = (150, 230, 255, 255)


@functools.lru_cache(maxsize=1)
def _font_path() -> str | None:
    """A TrueType sans-serif font: DejaVu Sans, which matplotlib bundles, found by its font
    manager (imported here: ~0.5-1 s, paid once per process and only when a HUD is drawn)."""
    from matplotlib import font_manager

    try:
        path: str = font_manager.findfont(
            font_manager.FontProperties(family="DejaVu Sans"), fallback_to_default=False
        )
    except ValueError:  # not found: Pillow's default font
        return None
    return path


def load_font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Return a sans-serif font of ``size_px`` pixels (Pillow's default font as a last resort)."""
    path = _font_path()
    if path is not None:
        return ImageFont.truetype(path, size_px)
    return ImageFont.load_default(size=size_px)


@dataclass(frozen=True)
class HudState:
    """What the HUD shows for one frame (SI units, radians).

    Attributes
    ----------
    time_s : float
        Flight time.
    altitude_m : float
        Centre-of-mass altitude above the ground.
    v_up_m_s, v_north_m_s : float
        Velocity components.
    pitch_rad : float
        Pitch from vertical (0 upright, -pi/2 horizontal, nose south).
    throttle : float
        Throttle fraction, 0..1.
    gimbal_rad : float
        Gimbal angle.
    touched_down : bool
        True from the touchdown time on.
    wind_up_m_s, wind_north_m_s : float
        The air velocity at the CM (0 in still air).
    gimbal_command_rad : float or None
        The controller's gimbal command before the actuators (None: the flown one is it).
    propellant_used_kg : float or None
        Propellant burned so far (None: constant mass).
    propellant_fraction : float or None
        Propellant left, as a fraction of what was above the dry mass (None: no dry mass).
    """

    time_s: float
    altitude_m: float
    v_up_m_s: float
    v_north_m_s: float
    pitch_rad: float
    throttle: float
    gimbal_rad: float
    touched_down: bool = False
    wind_up_m_s: float = 0.0
    wind_north_m_s: float = 0.0
    gimbal_command_rad: float | None = None
    propellant_used_kg: float | None = None
    propellant_fraction: float | None = None


class Hud:
    """HUD painter for frames of one size.

    Parameters
    ----------
    width, height : int
        Frame size, pixels.
    altitude_max_m : float
        Full scale of the altitude bar.
    speed_max_m_s : float
        Full scale of both speed bars (signed, centred at zero).
    throttle_min : float
        Throttle lower bound, marked on the throttle bar.
    gimbal_max_rad : float
        Full scale of the gimbal bar.
    title : str
        Small caption in the top-right corner ("" for none).
    world : bool
        Add the world's rows (wind and propellant) and the wind arrow; the first stage's HUD
        (False) is unchanged.
    wind_max_m_s : float
        Full scale of the wind bar and arrow.
    landing_altitude_m : float
        The CM's altitude at touchdown (m; default the seed's, its ``cm_to_gimbal_m``).
    max_touchdown_v_up_m_s : float
        The touchdown criterion on sink speed (m/s; default the scenario default's): faster than
        this near the ground turns the vertical-speed bar orange (:meth:`sinking_too_fast`).
    """

    def __init__(
        self,
        width: int,
        height: int,
        *,
        altitude_max_m: float,
        speed_max_m_s: float,
        throttle_min: float = 0.15,
        gimbal_max_rad: float = math.radians(12.0),
        title: str = "",
        world: bool = False,
        wind_max_m_s: float = 20.0,
        landing_altitude_m: float = Vehicle().cm_to_gimbal_m,
        max_touchdown_v_up_m_s: float = Touchdown().max_v_up_m_s,
    ) -> None:
        self.scale = s = max(height / 720.0, 0.25)
        self.altitude_max_m = max(float(altitude_max_m), 1.0)
        self.speed_max_m_s = max(float(speed_max_m_s), 1.0)
        self.throttle_min = float(throttle_min)
        self.gimbal_max_rad = max(float(gimbal_max_rad), 1e-6)
        self.font = load_font(max(int(17 * s), 6))
        self.font_big = load_font(max(int(24 * s), 7))
        self.font_small = load_font(max(int(13 * s), 5))
        # Panel layout (pixels, relative to the panel's top-left corner).
        self.pad = int(12 * s)
        self.row_h = int(34 * s)
        self.label_w = int(62 * s)
        self.bar_w = int(150 * s)
        self.bar_h = max(int(12 * s), 2)
        self.value_w = int(112 * s)
        self.dial_r = int(34 * s)
        self.world = world
        self.wind_max_m_s = max(float(wind_max_m_s), 1.0)
        self.landing_altitude_m = float(landing_altitude_m)
        self.max_touchdown_v_up_m_s = float(max_touchdown_v_up_m_s)
        self._rows = (
            "ALT",
            "V/S",
            "H/S",
            "PITCH",
            "THR",
            "GIMB",
            *(("WIND", "PROP") if world else ()),
        )
        rows = len(self._rows)
        self.panel_w = self.pad * 3 + self.label_w + self.bar_w + self.value_w
        self.panel_h = self.pad * 2 + int(34 * s) + rows * self.row_h
        self.origin = (int(16 * s), int(16 * s))
        self.panel_w = min(self.panel_w, width - self.origin[0])
        self.panel_h = min(self.panel_h, height - self.origin[1])
        self.width, self.height = width, height
        self.title = title
        self._static = self._draw_static()
        self._title_img = self._draw_title() if title else None

    # -- layout helpers --------------------------------------------------------------------
    def _bar_box(self, row: int) -> tuple[int, int, int, int]:
        x0 = self.pad * 2 + self.label_w
        y0 = self.pad + int(34 * self.scale) + row * self.row_h + (self.row_h - self.bar_h) // 2
        return x0, y0, x0 + self.bar_w, y0 + self.bar_h

    def _draw_static(self) -> Image.Image:
        img = Image.new("RGBA", (self.panel_w, self.panel_h), (0, 0, 0, 0))
        d = ImageDraw.Draw(img)
        d.rounded_rectangle(
            (0, 0, self.panel_w - 1, self.panel_h - 1), radius=int(10 * self.scale), fill=_PANEL
        )
        for row, label in enumerate(self._rows):
            x0, y0, x1, y1 = self._bar_box(row)
            d.text((self.pad, (y0 + y1) // 2), label, font=self.font, fill=_DIM, anchor="lm")
            d.rectangle((x0, y0, x1, y1), outline=_FRAME, width=1)
            if label in ("V/S", "H/S", "PITCH", "GIMB", "WIND"):  # signed bars: centre tick
                xc = (x0 + x1) // 2
                d.line((xc, y0 - 3, xc, y1 + 3), fill=_FRAME, width=1)
            if label == "THR":  # throttle floor
                xm = x0 + int(self.throttle_min * (x1 - x0))
                d.line((xm, y0 - 3, xm, y1 + 3), fill=_WARN, width=1)
        return img

    def _draw_title(self) -> Image.Image:
        w = int(self.font_small.getlength(self.title)) + 2 * self.pad
        h = int(22 * self.scale) + self.pad
        img = Image.new("RGBA", (w, h), (0, 0, 0, 0))
        d = ImageDraw.Draw(img)
        d.rounded_rectangle((0, 0, w - 1, h - 1), radius=int(6 * self.scale), fill=_PANEL)
        d.text((w // 2, h // 2), self.title, font=self.font_small, fill=_DIM, anchor="mm")
        return img

    def _signed(self, d: ImageDraw.ImageDraw, row: int, frac: float, colour) -> None:
        x0, y0, x1, y1 = self._bar_box(row)
        xc = (x0 + x1) / 2
        xe = xc + max(-1.0, min(1.0, frac)) * (x1 - x0) / 2
        m = self._inset()
        d.rectangle((min(xc, xe), y0 + m, max(xc, xe), y1 - m), fill=colour)

    def _unsigned(self, d: ImageDraw.ImageDraw, row: int, frac: float, colour) -> None:
        x0, y0, x1, y1 = self._bar_box(row)
        xe = x0 + max(0.0, min(1.0, frac)) * (x1 - x0)
        m = self._inset()
        d.rectangle((x0 + m, y0 + m, max(x0 + m, xe), y1 - m), fill=colour)

    def _inset(self) -> int:
        """Gap between a bar's frame and its fill, pixels (0 on tiny frames)."""
        return 2 if self.bar_h >= 6 else 0

    def _value(self, d: ImageDraw.ImageDraw, row: int, text: str) -> None:
        _, y0, x1, y1 = self._bar_box(row)
        d.text((x1 + self.pad, (y0 + y1) // 2), text, font=self.font, fill=_TEXT, anchor="lm")

    # -- per frame ---------------------------------------------------------------------------
    def sinking_too_fast(self, state: HudState) -> bool:
        """Whether the vertical-speed bar warns: sinking faster than the touchdown limit with
        the CM within one landing height of its landing altitude (below twice that altitude:
        40 m for the seed's 20 m), where too little height is left to brake."""
        near = state.altitude_m < 2.0 * self.landing_altitude_m
        return state.v_up_m_s < -self.max_touchdown_v_up_m_s and near

    def draw(self, frame: np.ndarray, state: HudState) -> None:
        """Paint the HUD onto ``frame`` in place.

        Parameters
        ----------
        frame : numpy.ndarray, shape (height, width, 3), uint8
            The rendered image (row 0 at the top).
        state : HudState
            Values to show.
        """
        ox, oy = self.origin
        crop = frame[oy : oy + self.panel_h, ox : ox + self.panel_w]
        img = Image.fromarray(crop).convert("RGBA")
        img.alpha_composite(self._static)
        d = ImageDraw.Draw(img)
        d.text((self.pad, self.pad), f"T+ {state.time_s:6.2f} s", font=self.font_big, fill=_TEXT)
        if state.touched_down:
            d.text(
                (self.panel_w - self.pad, self.pad + int(4 * self.scale)),
                "TOUCHDOWN",
                font=self.font,
                fill=_GOOD,
                anchor="ra",
            )
        self._unsigned(d, 0, state.altitude_m / self.altitude_max_m, _FILL)
        self._value(d, 0, f"{state.altitude_m:7.1f} m")
        vs_col = _WARN if self.sinking_too_fast(state) else _FILL
        self._signed(d, 1, state.v_up_m_s / self.speed_max_m_s, vs_col)
        self._value(d, 1, f"{state.v_up_m_s:+7.1f} m/s")
        self._signed(d, 2, state.v_north_m_s / self.speed_max_m_s, _FILL)
        self._value(d, 2, f"{state.v_north_m_s:+7.1f} m/s")
        pitch_deg = math.degrees(state.pitch_rad)
        self._signed(d, 3, pitch_deg / 90.0, _FILL)
        self._value(d, 3, f"{pitch_deg:+7.1f} deg")
        thr_col = _WARN if state.throttle > 0.999 else _FILL
        self._unsigned(d, 4, state.throttle, thr_col)
        self._value(d, 4, f"{100.0 * state.throttle:6.0f} %")
        self._signed(d, 5, state.gimbal_rad / self.gimbal_max_rad, _FILL)
        self._value(d, 5, f"{math.degrees(state.gimbal_rad):+7.1f} deg")
        if state.gimbal_command_rad is not None:
            self._command_tick(d, 5, state.gimbal_command_rad / self.gimbal_max_rad)
        if self.world:
            self._draw_world_rows(d, state)
        crop[...] = np.asarray(img)[..., :3]
        self._draw_attitude(frame, state)
        if self._title_img is not None:
            w, h = self._title_img.size
            x = self.width - w - ox
            region = frame[oy : oy + h, x : x + w]
            timg = Image.fromarray(region).convert("RGBA")
            timg.alpha_composite(self._title_img)
            region[...] = np.asarray(timg)[..., :3]

    def _command_tick(self, d: ImageDraw.ImageDraw, row: int, frac: float) -> None:
        """A tick on a signed bar where the command is (the fill is the flown value)."""
        x0, y0, x1, y1 = self._bar_box(row)
        x = (x0 + x1) / 2 + max(-1.0, min(1.0, frac)) * (x1 - x0) / 2
        w = max(int(3 * self.scale), 2)
        d.rectangle((x - w / 2, y0 - 4, x + w / 2, y1 + 4), fill=_COMMAND)

    def _draw_world_rows(self, d: ImageDraw.ImageDraw, state: HudState) -> None:
        """WIND: the north component (bar) and the speed; PROP: what is left and what burned."""
        speed = math.hypot(state.wind_up_m_s, state.wind_north_m_s)
        self._signed(d, 6, state.wind_north_m_s / self.wind_max_m_s, _WIND)
        self._value(d, 6, f"{speed:5.1f} m/s")
        if state.propellant_fraction is not None:
            low = state.propellant_fraction < 0.1
            self._unsigned(d, 7, state.propellant_fraction, _WARN if low else _FILL)
        used = state.propellant_used_kg
        self._value(d, 7, "const. mass" if used is None else f"{used / 1000.0:.2f} t used")

    def _draw_attitude(self, frame: np.ndarray, state: HudState) -> None:
        """Small dial under the panel: the vehicle's long axis and the thrust line, to scale."""
        r = self.dial_r
        size = 2 * r + 2 * self.pad
        ox = self.origin[0]
        oy = self.origin[1] + self.panel_h + int(8 * self.scale)
        if oy + size > self.height or ox + size > self.width:
            return
        region = frame[oy : oy + size, ox : ox + size]
        img = Image.fromarray(region).convert("RGBA")
        d = ImageDraw.Draw(img)
        c = size / 2
        d.ellipse((0, 0, size - 1, size - 1), fill=_PANEL)
        d.line((self.pad / 2, c, size - self.pad / 2, c), fill=_DIM, width=1)  # horizon
        # Screen: +x right = north, +y down = -up. Nose direction (north, up) = (sin, cos) phi.
        sx, sy = math.sin(state.pitch_rad), -math.cos(state.pitch_rad)
        w = max(int(5 * self.scale), 2)
        d.line((c - sx * r, c - sy * r, c + sx * r, c + sy * r), fill=_TEXT, width=w)
        d.ellipse((c + sx * r - w, c + sy * r - w, c + sx * r + w, c + sy * r + w), fill=_TEXT)
        if state.throttle > 0.0:
            a = state.pitch_rad + state.gimbal_rad
            px, py = -math.sin(a), math.cos(a)  # exhaust leaves opposite to the thrust
            ln = r * (0.3 + 0.7 * state.throttle)
            bx, by = c - sx * r, c - sy * r
            d.line((bx, by, bx + px * ln, by + py * ln), fill=_WARN, width=max(w - 1, 1))
        if self.world:
            self._wind_arrow(d, c, r, state)
        region[...] = np.asarray(img)[..., :3]

    def _wind_arrow(self, d: ImageDraw.ImageDraw, c: float, r: float, state: HudState) -> None:
        """The air's motion on the dial's lower half, to scale (full scale: the arrow spans
        the dial's width), clear of the horizon line."""
        wx, wy = state.wind_north_m_s / self.wind_max_m_s, -state.wind_up_m_s / self.wind_max_m_s
        length = math.hypot(wx, wy)
        if length < 1e-3:
            return
        k = min(length, 1.0) / length * 0.7 * r
        cy = c + 0.55 * r
        tx, ty = c + wx * k, cy + wy * k
        bx, by = c - wx * k, cy - wy * k
        d.line((bx, by, tx, ty), fill=_WIND, width=max(int(3 * self.scale), 2))
        ux, uy = (tx - bx) / (2 * k), (ty - by) / (2 * k)  # unit vector along the arrow
        head = max(6 * self.scale, 3)
        left = (tx - head * (ux - 0.5 * uy), ty - head * (uy + 0.5 * ux))
        right = (tx - head * (ux + 0.5 * uy), ty - head * (uy - 0.5 * ux))
        d.polygon([(tx, ty), left, right], fill=_WIND)
