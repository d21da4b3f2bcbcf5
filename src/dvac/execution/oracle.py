"""Oracles (headroom, not deployable): how much would *knowing* when to replan raise success at a given cost?

* ``oracle-shadow-eps0.05`` (:class:`ShadowOracle`): at every control step a shadow query from the current
  observation (its NFE counted, its chunk not executed unless adopted). The executor replans (adopts the
  shadow chunk, a committed call) when the shadow plan's first action differs from the committed next action
  by more than eps, ||s_0 - c_next|| (Euclidean over the action dimensions, environment units), and when the
  committed chunk has run out. An adopted chunk runs until a later adoption replaces it (at most H actions).

  Common random numbers: the rollout gives the query at step t the noise keyed by (episode, t) (the default
  :attr:`~dvac.execution.ChunkExecutor.noise_step`), the very noise a replan at step t gets under every other
  single-sample method. So an adopted chunk is exactly the chunk fixed-N would plan from that state (eps = 0
  adopts every step: fixed-1; eps = inf: fixed-H), and two shadow plans of the same state never differ by
  sampling noise. What remains in s_0 - c_next is the observation's effect *plus* the difference between the
  noise of step t and the noise of the committed chunk's step (a flow policy maps different noise to
  different chunks); on a policy whose plan does not depend on its noise (or is unimodal and sharp) the
  trigger is the observation's effect alone. ``policy_calls`` counts adoptions; ``queries`` and ``nfe`` count
  every shadow query. Signal recorded per query: ``shadow_divergence`` (None when the queue was empty).

* ``oracle-hindsight`` (:class:`HindsightOracle`, it needs the simulator: :class:`~dvac.execution.Simulator`,
  which the benchmark's ``run_unit`` supplies): at a decision of environment e at step t (the committed chunk
  c planned from the observation at t, as every method plans it):

  1. snapshot e's simulator (``Simulator.state_of``; the benchmark's is
     :meth:`dvac.bench.envs.MetaWorldEnv.get_state`: MuJoCo state plus the env's episode state, so a restored
     copy continues bit-identically);
  2. for every candidate N in ``HindsightConfig.candidates`` (1, 2, 4, 8, 16), restore the snapshot into a
     look-ahead env of its own, execute c[0:N], then continue with fixed-``continuation`` (c) replanning on
     the decision's grid until step t + ``horizon`` or the episode's end: a replan at t + N, then at every
     t + j*c after it (the first continuation chunk runs up to the next grid step; for N a multiple of c this
     is plain fixed-c). So the candidates differ only in when the first replan comes, and their later queries
     fall on the same steps: they get the rollout's noise of (layout seed, absolute step), the same for every
     candidate (common random numbers), in one batched call per step;
  3. commit to the best candidate (:func:`best_candidate`): success within the look-ahead first (earlier is
     better), else the higher reward (MetaWorld's shaped task progress, 0..10) at the look-ahead's last
     step; exact ties go to the larger N (fewer calls). The live env then executes c[0:N*], exactly what the
     winning look-ahead executed first.

  Cost: ``policy_calls`` counts the committed calls only; ``nfe``, ``queries`` and ``samples`` also count
  every look-ahead query (M per candidate row). Signals recorded per decision: ``lookahead_success_step``
  (per candidate, None when it did not succeed) and ``lookahead_reward``. The look-ahead may use its own
  policy adapter (``Simulator.lookahead_policy``, e.g. without the evaluation's fixed-size batch padding,
  which only buys batch-independence the look-ahead does not need: its batches depend on the env's own
  state alone).

  The realized look-ahead also *foresees* randomness no deployable rule can know: it replays the rollout's
  own future flow noise (common random numbers) and the snapshot's condition RNG (the actuation and
  observation noise the live episode will draw). So part of its headroom is foresight of sampling noise.

* ``oracle-hindsight-e<R>`` (the same class, ``HindsightConfig.replicates`` = R; e.g.
  ``oracle-hindsight-e8-k10``), the *expected-outcome* oracle: every candidate is judged over R look-ahead
  replicates, each a fresh draw of the world's randomness instead of the realized one. Replicate r restores
  the snapshot into a look-ahead env of its own per candidate, gives it a fresh condition RNG
  (``Simulator.reseed_lookahead(env, t, r)``) and feeds every look-ahead query at step s the fresh flow
  noise ``Simulator.replicate_noise_for(seed, t, r, s)`` (layout seed, decision step t, replicate r, step
  s), not the rollout's noise of (seed, s): so the oracle is reproducible, independent of which envs share
  a batch, and within one replicate the candidates still share their noise (common random numbers between
  candidates, not with the live episode). The decision maximizes :func:`expected_candidate`'s score, the
  realized score averaged over replicates: the success rate within the look-ahead first, then the earlier
  mean success step (over the replicates that succeeded), then the higher mean final reward (over all
  replicates), exact ties to the larger N; with R = 1 it orders candidates exactly as
  :func:`best_candidate` orders one replicate. The live rollout after the decision is unchanged (it runs
  c[0:N*] on its own noise, as every method does). What the expected oracle still knows is the snapshot
  itself: the true state, and on the ``perturbed`` condition the displacement schedule drawn at reset (only
  its fresh-RNG parts, e.g. re-drawn directions, differ). The gap between the realized and the expected
  oracle's headroom is the share that comes from foreseeing the noise, out of any state-based rule's
  reach; the expected oracle is the fair target for a gate.

  Cost: R x (the realized look-ahead's queries): at each look-ahead step one batched call of R x (the
  candidates that replan then) rows, M NFE per row, all counted in ``nfe``, ``queries`` and ``samples``;
  R x candidates look-ahead envs. The look-ahead of one decision is one batch; the decisions of several
  envs at one step are not batched together, as for the realized oracle: the look-ahead policy runs without
  the evaluation's fixed-size blocks, so a shared batch would make a row's last bits depend on which other
  envs decide at that step. Signals recorded per decision, per replicate (not aggregated):
  ``replicate_success_step`` and ``replicate_reward``, each (R, candidates) (the realized oracle's
  ``lookahead_*`` names are not used, so no reader takes one for the other); :func:`expected_scores`
  aggregates them.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import require_float, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import ORACLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["HindsightConfig", "HindsightFamily", "HindsightOracle", "ShadowConfig", "ShadowFamily", "ShadowOracle",
           "best_candidate", "expected_candidate", "expected_scores", "outcome_keys", "CRITERIA"]


@dataclass(frozen=True)
class ShadowConfig:
    """The shadow oracle."""

    eps: float
    """Replan when ||shadow first action - committed next action|| > eps (environment units, >= 0)."""

    def __post_init__(self) -> None:
        require_float("eps", self.eps, low=0.0)


class ShadowOracle(ChunkExecutor):
    """A shadow query every step; adopt it when its first action departs from the committed one by > eps."""

    def __init__(self, policy: ChunkPolicy, eps: float, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.eps = ShadowConfig(eps=eps).eps

    def _due(self) -> np.ndarray:
        return np.ones(self.num_envs, dtype=bool)

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        shadow = np.asarray(to_numpy(output.actions), dtype=np.float64)  # (b, H, A)
        b, horizon = shadow.shape[:2]
        divergence: list[float | None] = [None] * b
        adopt = np.ones(b, dtype=bool)
        for j, env in enumerate(env_ids):
            if self._remaining[env] == 0 and not self._in_flight[env]:
                continue  # the committed chunk has run out (or there is none yet): adopt
            committed = self._committed_next(int(env))
            divergence[j] = float(np.linalg.norm(shadow[j, 0] - committed))
            adopt[j] = divergence[j] > self.eps
        return Plan(n_exec=np.full(b, horizon, dtype=np.int64), tau=np.full(b, self.eps), adopt=adopt,
                    signals={"shadow_divergence": divergence})

    def _committed_next(self, env: int) -> np.ndarray:
        """The action the committed plan would send next (an arrived in-flight chunk first, with latency)."""
        if self._remaining[env] == 0 and self._in_flight[env]:
            return np.asarray(self._next[env, self._next_pos[env]], dtype=np.float64)
        return np.asarray(self._chunks[env, self._pos[env]], dtype=np.float64)

    def __repr__(self) -> str:
        return f"ShadowOracle(eps={self.eps}, num_envs={self.num_envs})"


class ShadowFamily:
    """``oracle-shadow-eps<E>``."""

    kind = "oracle-shadow"
    role = ORACLE
    examples = ("oracle-shadow-eps0.05",)
    syntax = "'oracle-shadow-eps<E>' (e.g. oracle-shadow-eps0.05)"
    _pattern = re.compile(rf"^oracle-shadow-eps({NUMBER})$")

    def parse(self, name: str) -> ShadowConfig | None:
        m = self._pattern.match(name)
        return ShadowConfig(eps=float(m.group(1))) if m else None

    def name(self, config: ShadowConfig) -> str:
        return f"oracle-shadow-eps{format_number(config.eps)}"

    def strategy(self, config: ShadowConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": "oracle-shadow", "eps": config.eps, "deployable": False,
                "noise": "keyed by (seed, control step): common random numbers with every single-sample method",
                "cost": {"queries_per_step": 1, "policy_calls": "adoptions", "nfe": "every shadow query"}}

    def check(self, config: ShadowConfig, chunk_size: int) -> None:
        """Any chunk size works."""

    def needs(self, config: ShadowConfig) -> Needs:
        return Needs()

    def build(self, config: ShadowConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return ShadowOracle(policy, config.eps, num_envs=context.num_envs, record=context.record)


# ----------------------------------------------------------------------------------------- hindsight
HINDSIGHT_CANDIDATES = (1, 2, 4, 8, 16)
CRITERIA = ("final", "mean")
"""The hindsight oracle's reward criteria (:attr:`HindsightConfig.criterion`)."""


def outcome_keys(replicates: int | None, criterion: str = "final") -> tuple[str, str]:
    """The trace keys of a hindsight oracle's outcomes: (success steps, the reward it judged by). Realized
    (``replicates`` None): ``lookahead_*``; expected: ``replicate_*``, (R, candidates) each; the reward is the
    last step's (``*_reward``) or, under ``criterion="mean"``, the look-ahead's mean (``*_mean_reward``)."""
    prefix = "lookahead" if replicates is None else "replicate"
    return f"{prefix}_success_step", f"{prefix}_mean_reward" if criterion == "mean" else f"{prefix}_reward"


@dataclass(frozen=True)
class HindsightConfig:
    """The hindsight oracle (:class:`HindsightOracle`; it needs the simulator).

    At a decision at step t (the committed chunk c planned from the observation at t), for every candidate
    N in ``candidates``: restore the simulator snapshot of step t, execute c[0:N], replan at t + N, then keep
    replanning every ``continuation`` steps on the decision's grid (t + j * continuation) until step
    t + ``horizon`` (or the episode's end): the candidates differ only in when the first replan comes. The
    look-ahead's policy calls use the benchmark's noise of (seed, step): all candidates share it. The committed N is the
    candidate with the best outcome: success within the look-ahead first (earlier is better), else the higher
    MetaWorld reward (its shaped task progress, 0..10) at the look-ahead's last step; exact ties go to the
    larger N (fewer calls). Only the committed call counts in ``policy_calls``; every look-ahead call counts in
    ``nfe`` (and ``queries``). With ``replicates`` = R the same look-ahead runs in R worlds of fresh flow noise
    and condition RNG instead of the realized one, and the score is averaged over them (the expected-outcome
    oracle, :func:`expected_candidate`).
    """

    candidates: tuple[int, ...] = HINDSIGHT_CANDIDATES
    """Candidate executed lengths (distinct, >= 1, <= H)."""
    horizon: int = 32
    """Look-ahead length in control steps from the decision (>= max candidate)."""
    continuation: int = 4
    """Replanning period after a candidate's own N actions, on the decision's grid (>= 1, <= H)."""
    max_seeds: int | None = None
    """Evaluate only the first K layout seeds of a unit (it is expensive); None: all of them."""
    replicates: int | None = None
    """None: judge each candidate on the realized randomness (the rollout's own flow noise and the snapshot's
    condition RNG). R >= 1: the expected-outcome oracle, each candidate judged over R replicates of fresh
    flow noise and a fresh condition RNG (:func:`expected_candidate`), at R times the look-ahead's cost."""
    criterion: str = "final"
    """The reward a candidate that does not succeed is judged by: ``"final"``, MetaWorld's reward at the
    look-ahead's last step; ``"mean"`` (``-rmean``), its mean over the look-ahead's steps (less tied to where the
    look-ahead happens to end). Success within the look-ahead comes first under both."""

    def __post_init__(self) -> None:
        if not isinstance(self.candidates, tuple) or not self.candidates:
            raise ValueError(f"candidates must be a non-empty tuple of ints, got candidates={self.candidates!r}")
        for n in self.candidates:
            require_int("candidates", n, low=1)
        if len(set(self.candidates)) != len(self.candidates):
            raise ValueError(f"candidates must be distinct, got candidates={self.candidates!r}")
        require_int("horizon", self.horizon, low=max(self.candidates))
        require_int("continuation", self.continuation, low=1)
        if self.max_seeds is not None:
            require_int("max_seeds", self.max_seeds, low=1)
        if self.replicates is not None:
            require_int("replicates", self.replicates, low=1)
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {list(CRITERIA)}, got criterion={self.criterion!r}")


class HindsightFamily:
    """``oracle-hindsight[-h<horizon>][-c<continuation>][-rmean][-e<replicates>][-k<first K seeds>]``."""

    kind = "oracle-hindsight"
    role = ORACLE
    examples = ("oracle-hindsight", "oracle-hindsight-k10", "oracle-hindsight-h16-c2-k1", "oracle-hindsight-e8-k10",
                "oracle-hindsight-h64-rmean-k10")
    syntax = ("'oracle-hindsight' optionally -h<look-ahead steps> -c<continuation n> -rmean (judged by the mean "
              "reward over the look-ahead, not its last step's) -e<R fresh-noise replicates: the expected outcome> "
              "-k<first K seeds> (e.g. oracle-hindsight-k10, oracle-hindsight-e8-k10)")
    _pattern = re.compile(r"^oracle-hindsight(?:-h(?P<h>\d+))?(?:-c(?P<c>\d+))?(?:-r(?P<r>mean))?(?:-e(?P<e>\d+))?"
                          r"(?:-k(?P<k>\d+))?$")

    def parse(self, name: str) -> HindsightConfig | None:
        m = self._pattern.match(name)
        if not m:
            return None
        return HindsightConfig(horizon=int(m["h"]) if m["h"] else 32, continuation=int(m["c"]) if m["c"] else 4,
                               max_seeds=int(m["k"]) if m["k"] else None,
                               replicates=int(m["e"]) if m["e"] is not None else None,
                               criterion=m["r"] or "final")

    def name(self, config: HindsightConfig) -> str:
        parts = ["oracle-hindsight"]
        if config.horizon != 32:
            parts.append(f"h{config.horizon}")
        if config.continuation != 4:
            parts.append(f"c{config.continuation}")
        if config.criterion != "final":
            parts.append(f"r{config.criterion}")
        if config.replicates is not None:
            parts.append(f"e{config.replicates}")
        if config.max_seeds is not None:
            parts.append(f"k{config.max_seeds}")
        if config.candidates != HINDSIGHT_CANDIDATES:  # not expressible in a name; refuse a silent alias
            raise ValueError(f"only candidates={HINDSIGHT_CANDIDATES} has a method name, got {config.candidates}")
        return "-".join(parts)

    def strategy(self, config: HindsightConfig, chunk_size: int) -> dict[str, Any]:
        strategy = {"kind": "oracle-hindsight", "candidates": list(config.candidates), "horizon": config.horizon,
                    "continuation": config.continuation, "max_seeds": config.max_seeds, "deployable": False,
                    "score": "success in the look-ahead (earlier first), else MetaWorld reward at its last step",
                    "cost": {"policy_calls": "committed calls only", "nfe": "committed + every look-ahead call"}}
        if config.criterion != "final":  # the default's strategy (and fingerprint) stay as they were
            strategy = {**strategy, "criterion": config.criterion,
                        "score": "success in the look-ahead (earlier first), else the mean MetaWorld reward over its "
                                 "steps"}
        if config.replicates is None:  # the realized oracle's strategy (and fingerprint) stay as they were
            return strategy
        reward = ("MetaWorld reward at the look-ahead's last step" if config.criterion == "final" else
                  "of the MetaWorld reward's mean over the look-ahead's steps")
        return {**strategy, "replicates": config.replicates,
                "noise": "fresh per replicate: flow noise keyed by (seed, decision step, replicate, step) and a "
                         "fresh condition RNG, not the rollout's",
                "score": "over the replicates: success rate, then mean success step (earlier first), then mean "
                         + reward,
                "cost": {"policy_calls": "committed calls only",
                         "nfe": "committed + every look-ahead call (replicates x the realized look-ahead's)"}}

    def check(self, config: HindsightConfig, chunk_size: int) -> None:
        too_long = [n for n in config.candidates if n > chunk_size]
        if too_long or config.continuation > chunk_size:
            raise ValueError(f"method {self.name(config)!r} needs candidates {list(config.candidates)} and continuation "
                             f"{config.continuation} <= the policy's chunk size H={chunk_size}")

    def needs(self, config: HindsightConfig) -> Needs:
        """Snapshots and look-ahead rollouts need the simulator; ``-k<K>`` runs the first K seeds only."""
        return Needs(simulator=True, max_seeds=config.max_seeds)

    def build(self, config: HindsightConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return build_with_simulator(HindsightOracle, self.name(config), config, policy, context)


def build_with_simulator(oracle_class: type[HindsightOracle], name: str, config: HindsightConfig, policy: ChunkPolicy,
                         context: BuildContext) -> HindsightOracle:
    """``oracle_class(policy, config, ...)`` wired to the context's simulator (snapshots, look-ahead envs, the
    rollout's noise); raises naming ``name`` where the context has none."""
    sim = context.simulator
    if sim is None:
        raise ValueError(f"method {name!r} needs BuildContext.simulator (snapshots and look-ahead "
                         "rollouts; the benchmark's run_unit supplies it), got none")
    if config.replicates is not None and (sim.replicate_noise_for is None or sim.reseed_lookahead is None):
        raise ValueError(f"method {name!r} needs Simulator.replicate_noise_for and Simulator.reseed_lookahead "
                         "(fresh noise for its look-ahead replicates), got "
                         f"replicate_noise_for={sim.replicate_noise_for!r}, reseed_lookahead={sim.reseed_lookahead!r}")
    return oracle_class(policy, config, state_of=sim.state_of, make_env=sim.make_env, noise_for=sim.noise_for,
                        lookahead_policy=sim.lookahead_policy, task_index=sim.task_index,
                        replicate_noise_for=sim.replicate_noise_for, reseed_lookahead=sim.reseed_lookahead,
                        num_envs=context.num_envs, record=context.record)


def best_candidate(candidates: Sequence[int], success_step: Sequence[int | None], reward: Sequence[float]) -> int:
    """Index of the winning candidate: max of (succeeded, -success step, final reward, N), lexicographically."""
    def key(i: int) -> tuple[bool, int, float, int]:
        step = success_step[i]
        return (step is not None, -(step if step is not None else 0), float(reward[i]), int(candidates[i]))

    return max(range(len(candidates)), key=key)


def expected_scores(success_step: Sequence[Sequence[int | None]], reward: Sequence[Sequence[float]]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per candidate, the expected outcome over R look-ahead replicates.

    Args:
        success_step: (R, C) the step of the first success within replicate r's look-ahead of candidate c,
            None where it did not succeed.
        reward: (R, C) the reward at the last step of that look-ahead.

    Returns:
        (C,) success rate (share of the R replicates that succeeded), (C,) mean success step over the
        replicates that succeeded (0.0 where none did), (C,) mean final reward over all R replicates.
    """
    rewards = np.asarray(reward, dtype=np.float64)
    if rewards.ndim != 2 or rewards.shape[0] < 1 or rewards.shape[1] < 1:
        raise ValueError(f"reward must be (replicates, candidates), got shape {rewards.shape}")
    if len(success_step) != rewards.shape[0] or any(len(row) != rewards.shape[1] for row in success_step):
        raise ValueError(f"success_step must be (replicates, candidates) = {rewards.shape}, got "
                         f"{[len(row) for row in success_step]} rows")
    succeeded = np.array([[s is not None for s in row] for row in success_step], dtype=bool)
    steps = np.array([[0.0 if s is None else float(s) for s in row] for row in success_step], dtype=np.float64)
    count = succeeded.sum(axis=0)
    mean_step = np.divide(steps.sum(axis=0), count, out=np.zeros(rewards.shape[1]), where=count > 0)
    return count / rewards.shape[0], mean_step, rewards.mean(axis=0)


def expected_candidate(candidates: Sequence[int], success_step: Sequence[Sequence[int | None]],
                       reward: Sequence[Sequence[float]]) -> int:
    """Index of the winning candidate over R replicates ((R, C) outcomes, see :func:`expected_scores`): max of
    (success rate, -mean success step, mean final reward, N), lexicographically. With R = 1 this is
    :func:`best_candidate` of the one replicate."""
    rate, mean_step, mean_reward = expected_scores(success_step, reward)
    if len(candidates) != len(rate):
        raise ValueError(f"outcomes are for {len(rate)} candidates, got candidates={list(candidates)}")

    def key(i: int) -> tuple[float, float, float, int]:
        return (float(rate[i]), -float(mean_step[i]), float(mean_reward[i]), int(candidates[i]))

    return max(range(len(candidates)), key=key)


class HindsightOracle(ChunkExecutor):
    """Commit, at each decision, to the candidate N_exec whose simulated look-ahead ends best.

    Args:
        policy: the chunk policy of the committed queries.
        config: the oracle's :class:`~dvac.execution.oracle.HindsightConfig`.
        state_of: ``state_of(env_id) -> snapshot`` of environment env_id's live simulator, now.
        make_env: builds one look-ahead env (same task and condition) with ``set_state(snapshot)``,
            ``step(a) -> (obs, reward, terminated, truncated, info)`` (``info["success"]``), ``episode_seed``
            and ``elapsed_steps``; one per candidate is built at the first decision.
        noise_for: ``noise_for(seed, step) -> (H, A)`` flow noise, the rollout's own.
        lookahead_policy: the policy of the look-ahead queries (default: ``policy``).
        task_index: task id passed to a multi-task policy's look-ahead queries (None: single task).
        replicate_noise_for: ``(seed, decision step, replicate, step) -> (H, A)`` fresh flow noise of the
            expected-outcome oracle's replicates (needed when ``config.replicates`` is set).
        reseed_lookahead: ``(env, decision step, replicate)``: a fresh condition RNG for a look-ahead env just
            restored from a snapshot (needed when ``config.replicates`` is set).
    """

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, config: HindsightConfig, *, state_of: Callable[[int], Any],
                 make_env: Callable[[], Any], noise_for: Callable[[int, int], np.ndarray],
                 lookahead_policy: ChunkPolicy | None = None, task_index: int | None = None,
                 replicate_noise_for: Callable[[int, int, int, int], np.ndarray] | None = None,
                 reseed_lookahead: Callable[[Any, int, int], None] | None = None, num_envs: int = 1,
                 record: bool = False, on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        if not isinstance(config, HindsightConfig):
            raise ValueError(f"config must be a HindsightConfig, got {type(config).__name__}")
        if config.replicates is not None and (replicate_noise_for is None or reseed_lookahead is None):
            raise ValueError(f"replicates={config.replicates} needs replicate_noise_for and reseed_lookahead (fresh "
                             f"noise per replicate), got replicate_noise_for={replicate_noise_for!r}, "
                             f"reseed_lookahead={reseed_lookahead!r}")
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.config = config
        self.state_of, self.make_env, self.noise_for = state_of, make_env, noise_for
        self.replicate_noise_for, self.reseed_lookahead = replicate_noise_for, reseed_lookahead
        self.lookahead_policy = policy if lookahead_policy is None else lookahead_policy
        self.task_index = task_index
        self._lookahead_envs: list[Any] = []
        self._obs: Any = None

    def _check_latency(self, d: int, horizon: int | None) -> None:
        if d:
            raise ValueError(f"the hindsight oracle does not simulate inference delay, got latency={d}")

    def _query(self, obs: Any, env_ids: np.ndarray) -> None:
        self._obs = obs
        try:
            super()._query(obs, env_ids)
        finally:
            self._obs = None

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        actions = np.asarray(to_numpy(output.actions))
        b, horizon = actions.shape[:2]
        too_long = [n for n in (*self.config.candidates, self.config.continuation) if n > horizon]
        if too_long:
            raise ValueError(f"candidates and continuation must be <= the chunk size H={horizon}, got {too_long}")
        observation, previous = _rows_of(self._obs, "observation", b), _rows_of(self._obs, "prev_observation", b)
        candidates, replicates = self.config.candidates, self.config.replicates
        by_mean = self.config.criterion == "mean"
        n_exec = np.zeros(b, dtype=np.int64)
        success_steps, rewards, mean_rewards = [], [], []
        for j, env in enumerate(env_ids):
            prev = observation[j] if previous is None else previous[j]
            steps, reward, mean_reward, nfe, queries = self._lookahead(int(env), actions[j], observation[j], prev)
            if replicates is None:
                best = best_candidate(candidates, steps, mean_reward if by_mean else reward)
            else:  # rows are (replicate, candidate), replicate-major
                k = len(candidates)
                steps = [steps[r * k:(r + 1) * k] for r in range(replicates)]
                reward = [reward[r * k:(r + 1) * k] for r in range(replicates)]
                mean_reward = [mean_reward[r * k:(r + 1) * k] for r in range(replicates)]
                best = expected_candidate(candidates, steps, mean_reward if by_mean else reward)
            n_exec[j] = candidates[best]
            success_steps.append(steps)
            rewards.append(reward)
            mean_rewards.append(mean_reward)
            self.nfe[env] += nfe
            self.queries[env] += queries
            self.samples[env] += queries
        steps_key, final_key = outcome_keys(replicates)
        signals = {steps_key: success_steps, final_key: rewards}
        if by_mean:  # recorded only where it is the criterion: the default's records stay as they were
            signals[outcome_keys(replicates, "mean")[1]] = mean_rewards
        return Plan(n_exec=n_exec, signals=signals)

    def _lookahead(self, env: int, chunk: np.ndarray, obs: np.ndarray, prev: np.ndarray
                   ) -> tuple[list[int | None], list[float], list[float], int, int]:
        """Roll every candidate out from env's current state, in each world: the realized one, or each of the R
        replicates (rows replicate-major: row r * C + c). (success steps, final rewards, mean rewards over the
        steps each row ran, NFE, queries), per row."""
        candidates, cont = self.config.candidates, self.config.continuation
        worlds = 1 if self.config.replicates is None else self.config.replicates
        rows = worlds * len(candidates)
        while len(self._lookahead_envs) < rows:
            self._lookahead_envs.append(self.make_env())
        snapshot = self.state_of(env)
        sims = self._lookahead_envs[:rows]
        for sim in sims:
            sim.set_state(snapshot)
        seed, start = int(sims[0].episode_seed), int(sims[0].elapsed_steps)
        if self.config.replicates is not None:
            for row, sim in enumerate(sims):
                self.reseed_lookahead(sim, start, row // len(candidates))
        queues = [list(chunk[:n]) for _ in range(worlds) for n in candidates]
        current = [np.asarray(obs, dtype=np.float64)] * rows
        before = [np.asarray(prev, dtype=np.float64)] * rows
        done = [False] * rows
        success_step: list[int | None] = [None] * rows
        reward = [0.0] * rows
        reward_sum, ran = [0.0] * rows, [0] * rows
        nfe = queries = 0
        for i in range(self.config.horizon):
            live = [c for c in range(rows) if not done[c]]
            if not live:
                break
            need = [c for c in live if not queues[c]]
            if need:
                noise = self._noise([c // len(candidates) for c in need], seed, start, start + i)
                out = self.lookahead_policy.predict_chunk(self._batch(need, current, before, noise))
                planned = np.asarray(to_numpy(out.actions))
                run = cont - i % cont  # up to the decision's replanning grid t + j * continuation
                for r, c in enumerate(need):
                    queues[c] = list(planned[r, :run])
                nfe += int(out.nfe) * len(need)
                queries += len(need)
            for c in live:
                o, rew, terminated, truncated, info = sims[c].step(queues[c].pop(0))
                before[c], current[c], reward[c] = current[c], np.asarray(o, dtype=np.float64), float(rew)
                reward_sum[c] += reward[c]
                ran[c] += 1
                if info.get("success") and success_step[c] is None:
                    success_step[c] = i
                done[c] = bool(terminated or truncated)
        mean_reward = [total / count if count else 0.0 for total, count in zip(reward_sum, ran, strict=True)]
        return success_step, reward, mean_reward, nfe, queries

    def _noise(self, worlds: list[int], seed: int, decision_step: int, step: int) -> np.ndarray:
        """(len(worlds), H, A) flow noise of look-ahead rows at ``step``: the rollout's own noise of (seed, step)
        for the realized oracle; replicate w's fresh noise of (seed, decision step, w, step) otherwise."""
        if self.config.replicates is None:
            noise = np.asarray(self.noise_for(seed, step), dtype=np.float32)
            return np.broadcast_to(noise, (len(worlds), *noise.shape)).copy()
        fresh = {w: np.asarray(self.replicate_noise_for(seed, decision_step, w, step), dtype=np.float32)
                 for w in sorted(set(worlds))}
        return np.stack([fresh[w] for w in worlds])

    def _batch(self, rows: list[int], current: list[np.ndarray], before: list[np.ndarray],
               noise: np.ndarray) -> dict[str, np.ndarray]:
        batch = {
            "observation": np.stack([current[c] for c in rows]).astype(np.float32),
            "prev_observation": np.stack([before[c] for c in rows]).astype(np.float32),
            "noise": noise,
        }
        if self.task_index is not None:
            batch["task_index"] = np.full(len(rows), self.task_index, dtype=np.int64)
        return batch

    def close(self) -> None:
        """Close the look-ahead envs."""
        for sim in self._lookahead_envs:
            sim.close()
        self._lookahead_envs = []

    def __repr__(self) -> str:
        return f"HindsightOracle({self.config}, num_envs={self.num_envs})"


def _rows_of(obs: Any, key: str, b: int) -> np.ndarray | None:
    """obs[key] as (b, O) float64 (obs a dict, or an array for "observation"); None when absent."""
    if isinstance(obs, dict):
        value = obs.get(key)
    else:
        value = obs if key == "observation" else None
    if value is None:
        return None
    value = np.asarray(to_numpy(value), dtype=np.float64)
    if value.shape[0] != b:
        raise ValueError(f"obs[{key!r}] must have {b} rows, got shape {value.shape}")
    return value
