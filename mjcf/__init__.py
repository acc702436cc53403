"""MJCF models of the starship-mj vehicle and its landing scene (XML shipped as package data).

``starship.xml`` is the vehicle alone (three joints: ``slide_x``, ``slide_z``, ``pitch``);
``scene.xml`` includes it and adds ground, landing pad, sky, lights and cameras.
"""

from __future__ import annotations

import pathlib

MJCF_DIR = pathlib.Path(__file__).resolve().parent
"""Folder that holds the MJCF files."""


def scene_path() -> pathlib.Path:
    """Return the path of ``scene.xml`` (vehicle + ground, pad, sky, lights, cameras)."""
    return MJCF_DIR / "scene.xml"


def vehicle_path() -> pathlib.Path:
    """Return the path of ``starship.xml`` (the vehicle body alone, no ground)."""
    return MJCF_DIR / "starship.xml"


__all__ = ["MJCF_DIR", "scene_path", "vehicle_path"]
