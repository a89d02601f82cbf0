"""Planar geometry of Algorithm 1 (the ego-centric frame): one helper per job.

Row-vector convention of the paper: ``p = (p̃ − o) · R(θ)`` with
``R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]]``, and headings ``ψ = wrap(ψ̃ − θ)``.
The inverse is ``p̃ = p · R(θ)ᵀ + o``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]
#: The period of an angle (rad).
TWO_PI = 2.0 * np.pi


def wrap_angle(angle: npt.ArrayLike) -> FloatArray:
    """Wrap angles into (−π, π].

    Args:
        angle: any shape, radians.

    Returns:
        Same shape, in (−π, π]; −π maps to π.
    """
    a = np.asarray(angle)
    shifted = np.pi - a
    # np.mod(x, 2π) is x itself for x in [0, 2π) (fmod is exact; a -0.0 comes back +0.0,
    # which π − x does not tell apart), and np.mod costs ~10x a comparison: only the
    # other elements go through it. The same values as ``π − mod(π − a, 2π)``, bit for bit.
    outside = ~((shifted >= 0.0) & (shifted < TWO_PI))  # NaN: outside
    if outside.any():
        if shifted.ndim == 0:
            shifted = np.mod(shifted, TWO_PI)
        else:
            shifted[outside] = np.mod(shifted[outside], TWO_PI)
    wrapped = np.pi - shifted
    return wrapped


def rotation_matrix(theta: npt.ArrayLike) -> FloatArray:
    """R(θ) of Algorithm 1.

    Args:
        theta: (...) radians.

    Returns:
        (..., 2, 2) with ``R = [[cos θ, −sin θ], [sin θ, cos θ]]``.
    """
    t = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    if t.ndim == 0:  # one angle: the same four values, without three np.stack calls
        return np.array([[c, -s], [s, c]], dtype=np.float64)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def city_to_ego(points: npt.ArrayLike, origin: npt.ArrayLike, theta: float) -> FloatArray:
    """Positions from city coordinates into one scene's ego frame (Algorithm 1, steps 1–3).

    Args:
        points: (..., 2) city coordinates.
        origin: (2,) the AV's city position at the current step.
        theta: the AV's city heading at the current step.

    Returns:
        (..., 2) float64 ego-frame coordinates.
    """
    p = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return p @ rotation_matrix(theta)


def rotate_to_ego(vectors: npt.ArrayLike, theta: float) -> FloatArray:
    """Free vectors (velocities) into the ego frame: rotation only, no translation.

    Args:
        vectors: (..., 2).
        theta: the AV's city heading at the current step.

    Returns:
        (..., 2) float64.
    """
    return np.asarray(vectors, dtype=np.float64) @ rotation_matrix(theta)


def ego_to_city(points: npt.ArrayLike, origin: npt.ArrayLike, theta: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`city_to_ego`, batched over scenes.

    Args:
        points: (S, ..., 2) ego-frame coordinates.
        origin: (S, 2) float64 per-scene origins.
        theta: (S,) float64 per-scene headings.

    Returns:
        (S, ..., 2) float64 city coordinates.
    """
    p = np.asarray(points, dtype=np.float64)
    S = p.shape[0]
    o = np.asarray(origin, dtype=np.float64).reshape(S, 2)
    rot_t = np.swapaxes(rotation_matrix(np.asarray(theta).reshape(S)), -1, -2)  # (S, 2, 2)
    flat = p.reshape(S, -1, 2)
    city = np.matmul(flat, rot_t) + o[:, None, :]
    return city.reshape(p.shape)
