"""Mass properties of a link from its collision volume (convex hulls) and a density."""

from __future__ import annotations

import numpy as np
import trimesh

from .robot_model import Inertial
from .settings import DEFAULT_DENSITY  # noqa: F401  (re-exported)

MIN_MASS = 1e-3  # kg; a link without volume (helper link) gets this tiny mass so MuJoCo accepts it
MIN_INERTIA = 1e-7  # kg m^2


def inertial_from_hulls(hulls: list[trimesh.Trimesh], density: float) -> Inertial:
    """Mass, centre of mass and inertia (about the COM) of the union of convex hulls (link frame).

    Overlapping hulls are counted twice: CoACD pieces touch but barely overlap, so this stays close.
    With no volume the link gets MIN_MASS at the hulls' centre (or the origin) and a tiny isotropic
    inertia.
    """
    mass, moment1, inertia_origin = 0.0, np.zeros(3), np.zeros((3, 3))
    for h in hulls:
        if h.volume <= 0:
            continue
        h = h.copy()
        h.density = density
        m, c = float(h.mass), np.asarray(h.center_mass)
        mass += m
        moment1 += m * c
        # inertia about the link origin: shift each hull's COM inertia by the parallel-axis theorem
        inertia_origin += np.asarray(h.moment_inertia) + m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    if mass < MIN_MASS:
        centre = np.mean([h.vertices.mean(axis=0) for h in hulls], axis=0) if hulls else np.zeros(3)
        return Inertial(MIN_MASS, centre, np.eye(3) * MIN_INERTIA)
    com = moment1 / mass
    inertia = inertia_origin - mass * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
    inertia = 0.5 * (inertia + inertia.T)
    # keep it strictly positive definite (MuJoCo refuses a flat inertia)
    evals = np.linalg.eigvalsh(inertia)
    if evals.min() < MIN_INERTIA:
        inertia = inertia + np.eye(3) * (MIN_INERTIA - min(evals.min(), 0.0))
    return Inertial(mass, com, inertia)
