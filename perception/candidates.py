"""The suction candidate: what perception produces and planning consumes."""

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SuctionCandidate:
    """A point to suck at, in the world frame.

    Attributes:
        p_W: the suction point on the object surface (m), shape (3,).
        n_W: the outward unit surface normal there, shape (3,); the cup
            approaches along -n_W.
        score: higher is better (a probability for the U-net, a heuristic
            score for other sources).
        pixel: optional (u, v) image pixel the point came from.
    """

    p_W: np.ndarray
    n_W: np.ndarray
    score: float
    pixel: tuple[int, int] | None = field(default=None)

    def __post_init__(self) -> None:
        p = np.asarray(self.p_W, dtype=float).reshape(3)
        n = np.asarray(self.n_W, dtype=float).reshape(3)
        norm = float(np.linalg.norm(n))
        if not np.all(np.isfinite(p)) or not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"SuctionCandidate needs a finite point and a non-zero normal, "
                             f"got p_W={p}, n_W={n}")
        object.__setattr__(self, "p_W", p)
        object.__setattr__(self, "n_W", n / norm)
        object.__setattr__(self, "score", float(self.score))


def sort_candidates(candidates: list[SuctionCandidate]) -> list[SuctionCandidate]:
    """Best first."""
    return sorted(candidates, key=lambda c: -c.score)
