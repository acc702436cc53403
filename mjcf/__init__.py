"""MJCF models of the starship-mj vehicle and its landing scene (XML shipped as package data).

``starship.xml`` is the vehicle alone (three joints: ``slide_x``, ``slide_z``, ``pitch``);
``landing_site.xml`` is the ground, landing pad, sky, lights and fixed cameras; ``scene.xml``
includes both (``starship_mj.vehicle_spec`` builds the same scene for any vehicle).
"""

from __future__ import annotations

import pathlib

MJCF_DIR = pathlib.Path(__file__).resolve().parent
"""Folder that holds the MJCF files."""


def scene_path() -> pathlib.Path:
    """Return the path of ``scene.xml`` (vehicle + ground, pad, sky, lights, cameras)."""
    return MJCF_DIR / "scene.xml"


def landing_site_path() -> pathlib.Path:
    """Return the path of ``landing_site.xml`` (the scene without a vehicle)."""
    return MJCF_DIR / "landing_site.xml"


def vehicle_path() -> pathlib.Path:
    """Return the path of ``starship.xml`` (the vehicle body alone, no ground)."""
    return MJCF_DIR / "starship.xml"


__all__ = ["MJCF_DIR", "landing_site_path", "scene_path", "vehicle_path"]
