"""Moving people: discs walking back and forth along polylines during a time window, then gone.

A person is a disc of ``radius_m`` (0.25 m) whose centre walks along ``path`` at ``speed_m_s``, from
``path[0]`` at ``t_start_s``, stands ``dwell_s`` at each end (people stop to talk), turns back (ping-pong),
until ``t_end_s``; outside ``[t_start_s, t_end_s)`` it is not in the world. Times are simulated seconds on
the robots' stamp clock (``stamp_ns * 1e-9``), so a replay sees the same people.

For ray casting a disc is the regular ``n_sides``-gon circumscribing it (its sides touch the circle), as
``(n_sides, 4)`` segments; sonar and IR both see people (``PERSON_MATERIAL`` is not blind).

``Crowd.random`` draws people deterministically from a seed: for each of the given paths, a start time
in a window, a duration, a speed and a dwell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PERSON_MATERIAL = "person"


@dataclass(frozen=True)
class Person:
    path: tuple[tuple[float, float], ...]
    t_start_s: float
    t_end_s: float
    speed_m_s: float = 0.8
    radius_m: float = 0.25
    dwell_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.path) < 2:
            msg = "a person's path needs at least 2 points"
            raise ValueError(msg)
        if not (self.t_end_s > self.t_start_s and self.speed_m_s > 0 and self.radius_m > 0 and self.dwell_s >= 0):
            msg = "need t_end_s > t_start_s, speed_m_s > 0, radius_m > 0 and dwell_s >= 0"
            raise ValueError(msg)

    @property
    def length_m(self) -> float:
        p = np.asarray(self.path)
        return float(np.hypot(*np.diff(p, axis=0).T).sum())

    def present(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_end_s

    def position(self, t_s: float) -> tuple[float, float]:
        """Centre at ``t_s`` (also outside the window: where the walk would be; check ``present``)."""
        p = np.asarray(self.path, dtype=np.float64)
        seg = np.hypot(*np.diff(p, axis=0).T)
        total = float(seg.sum())
        walk = total / self.speed_m_s
        # One cycle: walk out, stand, walk back, stand.
        t = max(t_s - self.t_start_s, 0.0) % (2.0 * (walk + self.dwell_s))
        if t < walk:
            s = t * self.speed_m_s
        elif t < walk + self.dwell_s:
            s = total
        elif t < 2.0 * walk + self.dwell_s:
            s = total - (t - walk - self.dwell_s) * self.speed_m_s
        else:
            s = 0.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        f = (s - cum[i]) / seg[i] if seg[i] > 0 else 0.0
        x, y = p[i] + f * (p[i + 1] - p[i])
        return float(x), float(y)


def disc_segments(cx: float, cy: float, radius_m: float, n_sides: int = 8) -> np.ndarray:
    """``(n_sides, 4)`` segments of the regular polygon circumscribing the disc."""
    rc = radius_m / math.cos(math.pi / n_sides)
    a = np.arange(n_sides + 1) * (2.0 * math.pi / n_sides)
    x = cx + rc * np.cos(a)
    y = cy + rc * np.sin(a)
    return np.stack([x[:-1], y[:-1], x[1:], y[1:]], axis=1)


class Crowd:
    """People in a world; ``segments_at(t_s)`` and ``positions_at(t_s)`` give those present at ``t_s``."""

    def __init__(self, people: Sequence[Person] = (), n_sides: int = 8) -> None:
        self.people: tuple[Person, ...] = tuple(people)
        self.n_sides = int(n_sides)

    @classmethod
    def random(
        cls,
        paths: Sequence[Sequence[tuple[float, float]]],
        seed: int,
        *,
        start_window_s: tuple[float, float] = (0.0, 60.0),
        duration_s: tuple[float, float] = (20.0, 40.0),
        speed_m_s: tuple[float, float] = (0.5, 1.0),
        dwell_s: tuple[float, float] = (0.0, 0.0),
        radius_m: float = 0.25,
    ) -> Crowd:
        """One person per path with start, duration, speed and dwell drawn uniformly from ``seed``."""
        rng = np.random.default_rng(seed)
        people = []
        for path in paths:
            t0 = float(rng.uniform(*start_window_s))
            people.append(
                Person(
                    tuple((float(x), float(y)) for x, y in path),
                    t0,
                    t0 + float(rng.uniform(*duration_s)),
                    float(rng.uniform(*speed_m_s)),
                    radius_m,
                    float(rng.uniform(*dwell_s)),
                )
            )
        return cls(people)

    def present(self, t_s: float) -> list[Person]:
        return [p for p in self.people if p.present(t_s)]

    def positions_at(self, t_s: float) -> np.ndarray:
        """``(k, 2)`` centres of the people present at ``t_s``."""
        pts = [p.position(t_s) for p in self.present(t_s)]
        return np.asarray(pts, dtype=np.float64).reshape(-1, 2)

    def segments_at(self, t_s: float) -> np.ndarray:
        """``(k * n_sides, 4)`` segments of the people present at ``t_s``."""
        parts = [disc_segments(*p.position(t_s), p.radius_m, self.n_sides) for p in self.present(t_s)]
        return np.vstack(parts) if parts else np.zeros((0, 4))

    @property
    def t_last_s(self) -> float:
        """When the last person leaves (0 for an empty crowd)."""
        return max((p.t_end_s for p in self.people), default=0.0)
