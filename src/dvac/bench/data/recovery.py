"""Recovery demonstrations: which attempts a collection perturbs, and their ``meta.json`` record."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # only for the annotations
    from dvac.bench.data.episode import ExpertEpisode
    from dvac.bench.envs import EnvConfig

__all__ = ["RecoveryLog"]


class RecoveryLog:
    """The perturbed attempts of one :func:`~dvac.bench.data.collect`, for ``meta.json``.

    A perturbed attempt ends in one of three ways: kept (the expert recovered and succeeded),
    dropped (it did not; counted like any failed demonstration) or never applied (no
    displacement was physically possible all episode: the attempt is an ordinary clean one,
    kept if it succeeded).
    """

    def __init__(self) -> None:
        self.episodes: list[dict[str, Any]] = []
        """Kept episodes with a displacement: episode_index, layout_seed, events."""
        self.kept = 0
        self.dropped_seeds: list[int] = []
        self.never_applied_seeds: list[int] = []

    def perturb_next(self, fraction: float, kept_total: int) -> bool:
        """Whether the next attempt is perturbed: while the kept episodes with a displacement
        number fewer than ``fraction * (kept_total + 1)`` (``kept_total`` kept so far), so
        that ``floor(fraction * N)`` of N kept episodes are perturbed, interleaved with clean
        ones."""
        return self.kept + 1 <= fraction * (kept_total + 1) + 1e-9

    def count(self, episode: ExpertEpisode, *, episode_index: int) -> None:
        """Record a perturbed attempt; ``episode_index`` is its index if it is kept."""
        if not episode.perturbations:
            self.never_applied_seeds.append(episode.layout_seed)
        elif episode.success:
            self.kept += 1
            self.episodes.append(
                {
                    "episode_index": int(episode_index),
                    "layout_seed": episode.layout_seed,
                    "events": [record.to_dict() for record in episode.perturbations],
                }
            )
        else:
            self.dropped_seeds.append(episode.layout_seed)

    def to_meta(self, fraction: float, config: EnvConfig) -> dict[str, Any]:
        """``meta.json``'s ``perturbation`` section (``config``: the perturbed attempts' config)."""
        attempts = self.kept + len(self.dropped_seeds)
        return {
            "fraction": fraction,
            "rule": "an attempt runs under the perturbed condition while the kept episodes with a "
            "displacement number fewer than fraction * (kept + 1); the expert recovers closed loop",
            "env_config": {
                "condition": config.condition,
                "perturbation_magnitude": config.perturbation_magnitude,
                "perturbation_step_range": list(config.perturbation_step_range),
                "perturbation_count": config.perturbation_count,
                "perturbation_while_operating": config.perturbation_while_operating,
            },
            "episodes": self.episodes,
            "counts": {
                "perturbed_attempts": attempts,
                "perturbed_kept": self.kept,
                "perturbed_dropped": len(self.dropped_seeds),
                "never_applied": len(self.never_applied_seeds),
            },
            "expert_recovery_rate": self.kept / attempts if attempts else None,
            "dropped_seeds": self.dropped_seeds,
            "never_applied_seeds": self.never_applied_seeds,
        }
