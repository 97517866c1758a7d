"""WGS-84 geodetic coordinates <-> a local East-North-Up plane (plain floats, no libraries).

A ``sensor_msgs/NavSatFix`` (latitude, longitude in degrees, altitude in m above the WGS-84
ellipsoid) becomes the controller's (x, y) = (east, north) around an **origin**
``(lat0, lon0, h0)`` (:class:`LocalFrame`):

* geodetic -> ECEF: ``N(phi) = a / sqrt(1 - e^2 sin^2 phi)``,
  ``X = (N + h) cos phi cos lam``, ``Y = (N + h) cos phi sin lam``,
  ``Z = (N (1 - e^2) + h) sin phi`` with ``a = 6378137 m``, ``f = 1 / 298.257223563``,
  ``e^2 = f (2 - f)``;
* ECEF -> ENU: ``d = P - P0``, ``e = -sin lam0 dX + cos lam0 dY``,
  ``n = -sin phi0 cos lam0 dX - sin phi0 sin lam0 dY + cos phi0 dZ``,
  ``u = cos phi0 cos lam0 dX + cos phi0 sin lam0 dY + sin phi0 dZ``.

The inverse (:meth:`LocalFrame.geodetic`, ECEF -> geodetic by fixed-point iteration on the
latitude to 1e-14 rad) writes NavSatFix messages from ENU positions (the bag exporter). The
plane is the tangent plane at the origin: over a few km its ``u`` departs from the local
vertical by ``d^2 / (2 R)`` (0.08 m at 1 km), which the controller's 2-D plane ignores.
"""

from __future__ import annotations

import math
from typing import NamedTuple

__all__ = ["A", "F", "E2", "geodetic_to_ecef", "ecef_to_geodetic", "LocalFrame"]

A = 6378137.0
"""WGS-84 semi-major axis, m."""
F = 1.0 / 298.257223563
"""WGS-84 flattening."""
E2 = F * (2.0 - F)
"""First eccentricity squared."""


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h: float) -> tuple[float, float, float]:
    """ECEF (X, Y, Z), m, of latitude / longitude (degrees) and ellipsoidal height (m)."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(phi), math.cos(phi)
    n = A / math.sqrt(1.0 - E2 * s * s)
    return (n + h) * c * math.cos(lam), (n + h) * c * math.sin(lam), (n * (1.0 - E2) + h) * s


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Latitude, longitude (degrees) and height (m) of ECEF (X, Y, Z) (iterated to 1e-14 rad)."""
    lam = math.atan2(y, x)
    p = math.hypot(x, y)
    phi = math.atan2(z, p * (1.0 - E2))

    def height(phi: float) -> tuple[float, float]:
        s = math.sin(phi)
        n = A / math.sqrt(1.0 - E2 * s * s)
        return n, (p / math.cos(phi) - n if abs(phi) < 1.5 else z / s - n * (1.0 - E2))

    for _ in range(20):
        n, h = height(phi)
        new = math.atan2(z, p * (1.0 - E2 * n / (n + h)))
        done, phi = abs(new - phi) < 1e-14, new
        if done:
            break
    return math.degrees(phi), math.degrees(lam), height(phi)[1]


class LocalFrame(NamedTuple):
    """The ENU plane around ``(latitude, longitude, altitude)`` (degrees, degrees, m)."""

    latitude: float
    longitude: float
    altitude: float = 0.0

    def enu(self, lat_deg: float, lon_deg: float, h: float) -> tuple[float, float, float]:
        """(east, north, up), m, of a geodetic point."""
        x0, y0, z0 = geodetic_to_ecef(self.latitude, self.longitude, self.altitude)
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, h)
        dx, dy, dz = x - x0, y - y0, z - z0
        phi, lam = math.radians(self.latitude), math.radians(self.longitude)
        sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        e = -sl * dx + cl * dy
        n = -sp * cl * dx - sp * sl * dy + cp * dz
        u = cp * cl * dx + cp * sl * dy + sp * dz
        return e, n, u

    def geodetic(self, e: float, n: float, u: float = 0.0) -> tuple[float, float, float]:
        """Latitude, longitude (degrees) and height (m) of the ENU point (e, n, u)."""
        x0, y0, z0 = geodetic_to_ecef(self.latitude, self.longitude, self.altitude)
        phi, lam = math.radians(self.latitude), math.radians(self.longitude)
        sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        dx = -sl * e - sp * cl * n + cp * cl * u
        dy = cl * e - sp * sl * n + cp * sl * u
        dz = cp * n + sp * u
        return ecef_to_geodetic(x0 + dx, y0 + dy, z0 + dz)
