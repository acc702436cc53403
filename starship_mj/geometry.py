"""The vehicle's shape from three numbers: length, diameter and the CM's height above the feet.

``mjcf/starship.xml`` is the seed vehicle (50 m long, 9 m in diameter, CM 20 m above the feet
plane). Every other vehicle is the same design stretched to its own numbers
(``docs/vehicle.md``): the feet plane (which is also the gimbal point) lies ``cm_to_gimbal_m``
aft of the CM and the nose tip ``length_m - cm_to_gimbal_m`` ahead of it; sizes across the hull
(radii, engines, the leg footprint, flaps) and the engine section's height follow the diameter;
the hull tube fills what is left between the engine section and the nose ogive, whose length is
one diameter. This module holds the numbers only (no MuJoCo): the MJCF builder
(:mod:`starship_mj.vehicle_spec`) places the parts, and scenario validation asks
:func:`min_length_m` whether a hull has room for them.

Units: metres; positions are along the body's long axis from the CM, +z toward the nose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SEED_LENGTH_M = 50.0
SEED_DIAMETER_M = 9.0
# The seed's nose ogive is as long as the hull is wide.
NOSE_LENGTHS_PER_DIAMETER = 1.0
# The seed's cylindrical tube begins 1.7 m above the feet plane: the aft skirt, the engines (their
# bells end 0.3 m above the soles) and the feet fit in this engine section.
SEED_ENGINE_SECTION_M = 1.7
# The seed's feet: centres 5.0 m from the axis (0.5 m outside the hull), soles 0.9 m square
# (half side 0.45 m) and turned with their leg, on six legs at these azimuths from the body +x axis.
SEED_FOOTPRINT_RADIUS_M = 5.0
SEED_FOOT_HALF_M = 0.45
LEG_AZIMUTHS_DEG = (30.0, 90.0, 150.0, 210.0, 270.0, 330.0)
# A hull needs some tube between its engine section and its nose: at least this many diameters
# (the seed has 39.3 / 9 = 4.4). Shorter "vehicles" are a nose on a skirt, not this design.
MIN_TUBE_DIAMETERS = 0.5


@dataclass(frozen=True)
class VehicleGeometry:
    """The hull's three defining numbers (m) and the part layout that follows from them.

    Attributes
    ----------
    length_m : float
        Feet plane to nose tip.
    diameter_m : float
        Hull diameter.
    cm_to_gimbal_m : float
        CM to the feet plane (the gimbal point), along the long axis.
    """

    length_m: float = SEED_LENGTH_M
    diameter_m: float = SEED_DIAMETER_M
    cm_to_gimbal_m: float = 20.0

    @property
    def radial_scale(self) -> float:
        """Sizes across the hull (and the engine section's height) relative to the seed's."""
        return self.diameter_m / SEED_DIAMETER_M

    @property
    def length_scale(self) -> float:
        """Length relative to the seed's (the tracking camera's distance follows it)."""
        return self.length_m / SEED_LENGTH_M

    @property
    def radius_m(self) -> float:
        """Hull radius (m)."""
        return self.diameter_m / 2.0

    @property
    def feet_z_m(self) -> float:
        """Body z of the feet soles and the gimbal point (m, negative: aft of the CM)."""
        return -self.cm_to_gimbal_m

    @property
    def nose_z_m(self) -> float:
        """Body z of the nose tip (m)."""
        return self.length_m - self.cm_to_gimbal_m

    @property
    def nose_length_m(self) -> float:
        """Length of the nose ogive (m)."""
        return NOSE_LENGTHS_PER_DIAMETER * self.diameter_m

    @property
    def engine_section_m(self) -> float:
        """Feet plane to the start of the cylindrical tube (m)."""
        return SEED_ENGINE_SECTION_M * self.radial_scale

    @property
    def tube_z_m(self) -> tuple[float, float]:
        """Body z of the cylindrical tube's aft and forward ends (m)."""
        return self.feet_z_m + self.engine_section_m, self.nose_z_m - self.nose_length_m

    @property
    def footprint_radius_m(self) -> float:
        """Distance of the feet centres from the long axis (m)."""
        return SEED_FOOTPRINT_RADIUS_M * self.radial_scale

    @property
    def feet_half_span_m(self) -> float:
        """Farthest sole point from the axis in the pitch plane (m): 4.945 m for the seed.

        :func:`feet_half_span_m` of the diameter (the feet stick out of the hull's radius).
        """
        return feet_half_span_m(self.diameter_m)

    @property
    def hull_corners_m(self) -> tuple[tuple[float, float], ...]:
        """Body ``(x, z)`` corners of the vehicle's pitch-plane outline (m): the feet plane out to
        the feet's edge and the nose tip one radius either side of the axis (the outline of
        ``physics.hull_corner_heights``)."""
        aft, nose = self.feet_half_span_m, self.radius_m
        return (
            (-aft, self.feet_z_m),
            (aft, self.feet_z_m),
            (-nose, self.nose_z_m),
            (nose, self.nose_z_m),
        )

    def lowest_corner_m(self, altitude_m: float, pitch_rad: float) -> float:
        """World altitude (m) of the rectangle's lowest corner with the CM at ``altitude_m``."""
        c, s = math.cos(pitch_rad), math.sin(pitch_rad)
        return altitude_m + min(z * c - x * s for x, z in self.hull_corners_m)

    def with_cm_offset(self, cm_offset_m: float) -> VehicleGeometry:
        """The same hull with its CM ``cm_offset_m`` toward the nose (feet further below it)."""
        return VehicleGeometry(
            self.length_m, self.diameter_m, self.cm_to_gimbal_m + float(cm_offset_m)
        )


def feet_half_span_m(diameter_m: float) -> float:
    """Farthest sole point from the long axis in the pitch plane (body x-z) (m).

    A square foot of half side ``h`` whose centre sits at radius ``R`` and azimuth ``a`` (turned
    with its leg) reaches ``|R cos a| + h (|cos a| + |sin a|)`` along body x; the widest of the
    six. Sizes across the hull follow the diameter (``docs/vehicle.md``).
    """
    scale = diameter_m / SEED_DIAMETER_M
    radius, half = SEED_FOOTPRINT_RADIUS_M * scale, SEED_FOOT_HALF_M * scale
    reach = []
    for azimuth in LEG_AZIMUTHS_DEG:
        c, s = abs(math.cos(math.radians(azimuth))), abs(math.sin(math.radians(azimuth)))
        reach.append(radius * c + half * (c + s))
    return max(reach)


def min_length_m(diameter_m: float) -> float:
    """Shortest hull (m) of this diameter: engine section, nose and :data:`MIN_TUBE_DIAMETERS`."""
    per_diameter = SEED_ENGINE_SECTION_M / SEED_DIAMETER_M + NOSE_LENGTHS_PER_DIAMETER
    return diameter_m * (per_diameter + MIN_TUBE_DIAMETERS)
