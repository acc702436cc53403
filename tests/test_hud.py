"""The HUD's font (matplotlib's font manager finds the bundled DejaVu Sans) and a drawn panel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import ImageFont

from starship_mj import hud
from starship_mj.hud import Hud, HudState, load_font


def test_font_manager_finds_matplotlibs_dejavu_sans() -> None:
    import matplotlib

    path = hud._font_path()
    assert path is not None
    assert Path(path).name == "DejaVuSans.ttf"
    assert Path(path).is_file()
    # The copy that ships with matplotlib (a dependency), so no system font is needed.
    assert Path(matplotlib.get_data_path()) in Path(path).parents


def test_fonts_are_truetype_at_the_requested_size() -> None:
    font = load_font(20)
    assert isinstance(font, ImageFont.FreeTypeFont)
    assert font.size == 20
    # Larger type is wider: a scalable font, not Pillow's fixed bitmap.
    assert load_font(40).getlength("ALT 550 m") > 1.8 * font.getlength("ALT 550 m")


def test_the_panel_is_drawn_with_text() -> None:
    frame = np.zeros((360, 640, 3), dtype=np.uint8)
    painter = Hud(640, 360, altitude_max_m=550.0, speed_max_m_s=123.0, title="test")
    state = HudState(
        time_s=3.2,
        altitude_m=300.0,
        v_up_m_s=-60.0,
        v_north_m_s=4.0,
        pitch_rad=-0.8,
        throttle=0.7,
        gimbal_rad=0.05,
    )
    painter.draw(frame, state)
    panel = frame[: painter.panel_h, : painter.panel_w]
    # Bright glyph pixels on the dark panel: the text was rendered.
    assert np.count_nonzero(panel.max(axis=2) > 200) > 200


def test_the_world_rows_show_wind_propellant_and_the_commanded_gimbal() -> None:
    plain = Hud(640, 360, altitude_max_m=550.0, speed_max_m_s=123.0)
    painter = Hud(640, 360, altitude_max_m=550.0, speed_max_m_s=123.0, world=True,
                  wind_max_m_s=12.0)  # fmt: skip
    assert painter.panel_h == plain.panel_h + 2 * plain.row_h  # WIND and PROP, nothing else
    state = HudState(
        time_s=3.2, altitude_m=300.0, v_up_m_s=-60.0, v_north_m_s=4.0, pitch_rad=-0.8,
        throttle=0.7, gimbal_rad=0.05, wind_up_m_s=1.0, wind_north_m_s=9.0,
        gimbal_command_rad=-0.1, propellant_used_kg=2500.0, propellant_fraction=0.6,
    )  # fmt: skip
    frame = np.zeros((360, 640, 3), dtype=np.uint8)
    painter.draw(frame, state)

    def count(colour: tuple[int, ...], region: np.ndarray) -> int:
        return int(np.count_nonzero(np.all(region == colour[:3], axis=2)))

    panel = frame[: painter.origin[1] + painter.panel_h, : painter.origin[0] + painter.panel_w]
    assert count(hud._COMMAND, panel) > 20  # the command's tick on the gimbal bar
    assert count(hud._WIND, panel) > 20  # the wind bar
    dial = frame[painter.origin[1] + painter.panel_h :]
    assert count(hud._WIND, dial) > 20  # the wind arrow on the attitude dial


def test_the_sink_warning_follows_the_vehicle_and_the_touchdown_limit() -> None:
    def state(altitude_m: float, v_up_m_s: float) -> HudState:
        return HudState(time_s=8.0, altitude_m=altitude_m, v_up_m_s=v_up_m_s, v_north_m_s=0.0,
                        pitch_rad=0.0, throttle=0.5, gimbal_rad=0.0)  # fmt: skip

    seed = Hud(640, 360, altitude_max_m=550.0, speed_max_m_s=123.0)
    # The seed: CM at 20 m on touchdown, 2 m/s limit: warns below 40 m sinking faster than 2 m/s.
    assert seed.sinking_too_fast(state(39.0, -3.0))
    assert not seed.sinking_too_fast(state(41.0, -3.0))
    assert not seed.sinking_too_fast(state(39.0, -1.5))
    # A taller vehicle lands with its CM at 24 m (twice: 48 m); a stricter limit warns sooner.
    tall = Hud(640, 360, altitude_max_m=550.0, speed_max_m_s=123.0, landing_altitude_m=24.0,
               max_touchdown_v_up_m_s=1.0)  # fmt: skip
    assert tall.sinking_too_fast(state(45.0, -1.5))
    assert not tall.sinking_too_fast(state(49.0, -1.5))
