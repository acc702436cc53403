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
