"""Does each parameter of a family reach the dynamics? The test `multipolar envs check FAMILY` runs,
and the project's own tests run on the built-in families.

With fixed actions and a fixed reset seed, an env at the ranges' midpoints is rolled out against
the same env with one parameter moved to 90 % of its range. A parameter whose rollout is the same
observation for observation has no effect: a mistake a table of parameters cannot show (e.g.
gymnasium's CartPole caches `total_mass` in __init__; setting `masscart` after it changes nothing).
Two more properties make the comparison meaningful, and are checked too: the same parameters
replay the same trajectory (determinism), and an instance stepped while another with other
parameters steps in between still replays it (instances share no state, e.g. class attributes).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from multipolar_cli.envs.base import DEFAULT_PHYSICS, EnvFamily
from multipolar_cli.errors import UserError

CHANGED_AT = 0.9  # the changed parameter's position in its range; the others sit at 0.5
OTHER_AT = 0.2  # the interleaved instance's parameters in the isolation check
MAX_STEPS = 100_000


def at(family: EnvFamily, frac: float, **override: float) -> dict[str, float]:
    """Every parameter at `frac` of its range (0 = low, 1 = high), except those given."""
    return {**{p.name: p.low + frac * (p.high - p.low) for p in family.params}, **override}


def _bounded_box(space: gym.Space) -> bool:
    return isinstance(space, spaces.Box) and bool(np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high)))


@dataclass(frozen=True)
class ActionPlan:
    """Fixed actions. Those of a bounded Box are fractions of its range, so that an instance whose
    parameters move the action bounds (e.g. a maximum torque) gets the same relative actions within
    its own bounds: a bound that moves nothing but the space then shows as no effect."""

    actions: np.ndarray | list
    relative: bool

    @classmethod
    def draw(cls, space: gym.Space, n: int, seed: int) -> ActionPlan:
        if _bounded_box(space):
            return cls(np.random.default_rng(seed).uniform(size=(n, *space.shape)), True)
        space.seed(seed)
        return cls([space.sample() for _ in range(n)], False)

    def action(self, i: int, space: gym.Space) -> Any:
        a = self.actions[i % len(self.actions)]
        if not self.relative:
            return a
        if not _bounded_box(space) or space.shape != a.shape:
            raise UserError(f"the action space changes kind with the parameters ({space}): cannot compare rollouts")
        return (space.low + a * (space.high - space.low)).astype(space.dtype)


def _flat(env: gym.Env, obs: Any) -> np.ndarray:
    return np.asarray(spaces.flatten(env.observation_space, obs), dtype=np.float64)


def rollout(env: gym.Env, plan: ActionPlan, steps: int, seed: int, other: gym.Env | None = None) -> np.ndarray:
    """Observations of `steps` steps from reset(seed), resetting (unseeded: the env's own generator
    goes on) when an episode ends. With `other`, that env is stepped before and after every step."""
    obs, _ = env.reset(seed=seed)
    traj = [_flat(env, obs)]
    if other is not None:
        other.reset(seed=seed + 1)

    def step_other(i: int) -> None:
        _, _, terminated, truncated, _ = other.step(plan.action(i + 1, other.action_space))
        if terminated or truncated:
            other.reset()

    for i in range(steps):
        if other is not None:
            step_other(2 * i)
        obs, _, terminated, truncated, _ = env.step(plan.action(i, env.action_space))
        traj.append(_flat(env, obs))
        if terminated or truncated:
            obs, _ = env.reset()
        if other is not None:
            step_other(2 * i + 1)
    return np.asarray(traj)


def max_diff(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return float("inf")
    d = np.abs(a - b)
    d[np.isnan(a) & np.isnan(b)] = 0.0
    return float(np.nan_to_num(d, nan=np.inf).max(initial=0.0))


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Same trajectory up to float noise (np.allclose's tolerances), the two parameters' effect aside."""
    return a.shape == b.shape and bool(np.allclose(a, b, equal_nan=True))


@dataclass(frozen=True)
class ParamEffect:
    name: str
    base: float
    changed: float
    max_obs_diff: float  # largest |observation difference| over the rollout
    effective: bool
    # what the changed parameter does to the spaces, e.g. "observation space Box(..., (2,)) -> Box(..., (4,))":
    # sources of one instance then cannot act in another (None: the same spaces)
    changes_spaces: str | None = None


@dataclass(frozen=True)
class CheckResult:
    family: str
    env_id: str
    physics: str
    steps: int
    seed: int
    params: tuple[ParamEffect, ...]
    replay_max_obs_diff: float  # the same parameters twice: 0 if deterministic
    isolation_max_obs_diff: float  # with another instance stepped in between: 0 if isolated
    preset_error: str | None = None

    @property
    def deterministic(self) -> bool:
        return self.replay_max_obs_diff == 0.0

    @property
    def isolated(self) -> bool:
        return self.isolation_max_obs_diff == 0.0

    @property
    def no_effect(self) -> list[str]:
        return [p.name for p in self.params if not p.effective]

    @property
    def changing_spaces(self) -> list[str]:
        return [p.name for p in self.params if p.changes_spaces is not None]

    @property
    def ok(self) -> bool:
        return not self.no_effect and not self.changing_spaces and self.deterministic and self.isolated \
            and self.preset_error is None

    def to_json(self) -> dict[str, Any]:
        def number(x: float) -> float | str:
            return x if np.isfinite(x) else str(x)  # JSON has no inf

        return {"env": self.family, "env_id": self.env_id, "physics": self.physics, "steps": self.steps,
                "seed": self.seed, "ok": self.ok, "deterministic": self.deterministic,
                "replay_max_obs_diff": number(self.replay_max_obs_diff), "isolated": self.isolated,
                "isolation_max_obs_diff": number(self.isolation_max_obs_diff), "preset_error": self.preset_error,
                "params": [{**asdict(p), "max_obs_diff": number(p.max_obs_diff)} for p in self.params]}


def check_family(family: EnvFamily, steps: int = 100, seed: int = 0, physics: str = DEFAULT_PHYSICS,
                 params: Sequence[str] | None = None, base: Mapping[str, float] | None = None) -> CheckResult:
    """Roll the family out at `base` (default: the ranges' midpoints) against each parameter moved to
    90 % of its range; then `base` again, alone and with another instance stepped in between."""
    if not 1 <= steps <= MAX_STEPS:
        raise UserError(f"--steps must be between 1 and {MAX_STEPS:,}, got {steps}")
    family.check_physics(physics)
    names = list(params) if params is not None else family.param_names
    for n in names:
        family.param(n)  # unknown names are a one-line error
    base = dict(base) if base is not None else at(family, 0.5)
    opened: list[gym.Env] = []

    def make(params: Mapping[str, float]) -> gym.Env:
        opened.append(family.make(params, physics))
        return opened[-1]

    try:
        reference_env = make(base)
        plan = ActionPlan.draw(reference_env.action_space, steps, seed)
        reference = rollout(reference_env, plan, steps, seed)
        effects = []
        for name in names:
            p = family.param(name)
            changed = {**base, name: p.low + CHANGED_AT * (p.high - p.low)}
            env = make(changed)
            low_end = make({**base, name: p.low + (1 - CHANGED_AT) * (p.high - p.low)})
            moved = _space_change(reference_env, env) or _space_change(reference_env, low_end)
            if moved is not None:  # rollouts in other spaces do not compare
                effects.append(ParamEffect(name, base[name], changed[name], float("nan"), True, moved))
                continue
            traj = rollout(env, plan, steps, seed)
            effects.append(ParamEffect(name, base[name], changed[name], max_diff(reference, traj),
                                       not same(reference, traj)))
        replay = rollout(make(base), plan, steps, seed)
        # `a` is made before `b`: state shared through the class or module would reach `a` from `b`
        a, b = make(base), make(at(family, OTHER_AT))
        interleaved = rollout(a, plan, steps, seed, other=b)
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - a plugin's apply or env failing is the user's to read, in one line
        from multipolar_cli.envs import FAMILIES

        first = str(e).strip().splitlines()
        raise UserError(f"{FAMILIES.describe(family.name)}: building or stepping {family.env_id} failed: "
                        f"{type(e).__name__}: {first[0] if first else ''}") from None
    finally:
        for env in opened:
            env.close()
    return CheckResult(family.name, family.env_id, physics, steps, seed, tuple(effects),
                       _exact_diff(reference, replay), _exact_diff(reference, interleaved), _preset_error(family))


def _space_change(a: gym.Env, b: gym.Env) -> str | None:
    """How b's spaces differ from a's where a source would notice: the observations' kind and shape, the
    actions' kind, shape and bounds (what `zoo.store.check_fits` compares); None if they do not."""
    def observed(s: gym.Space) -> tuple:
        return type(s).__name__, s.shape, getattr(s, "n", None)

    def acted(s: gym.Space) -> tuple:
        box = isinstance(s, spaces.Box)
        return type(s).__name__, s.shape, getattr(s, "n", None), \
            (s.low.tolist(), s.high.tolist()) if box else None

    if observed(a.observation_space) != observed(b.observation_space):
        return f"observation space {a.observation_space} -> {b.observation_space}"
    if acted(a.action_space) != acted(b.action_space):
        return f"action space {a.action_space} -> {b.action_space}"
    return None


def _exact_diff(a: np.ndarray, b: np.ndarray) -> float:
    """0 for exactly the same trajectory, else its largest difference (never 0)."""
    if a.shape == b.shape and np.array_equal(a, b, equal_nan=True):
        return 0.0
    return max_diff(a, b) or float("nan")


def _preset_error(family: EnvFamily) -> str | None:
    from multipolar_cli.training.config import check_preset  # torch: only once the rollouts are done

    try:
        check_preset(family)
    except UserError as e:
        return str(e)
    return None


def observation_batch(env: gym.Env, n: int, seed: int = 0, every: int = 3) -> np.ndarray:
    """(n, obs_dim) raw observations of `env` as a source sees them: the reset state, then every `every`-th
    state under seeded random actions (a new episode where one ends)."""
    plan = ActionPlan.draw(env.action_space, n * every, seed)
    obs, _ = env.reset(seed=seed)
    rows = [_flat(env, obs)]
    for i in range(1, n * every):
        obs, _, terminated, truncated, _ = env.step(plan.action(i, env.action_space))
        if terminated or truncated:
            obs, _ = env.reset()
        if i % every == 0 and len(rows) < n:
            rows.append(_flat(env, obs))
    box = isinstance(env.observation_space, spaces.Box)
    return np.asarray(rows, dtype=env.observation_space.dtype if box else np.float64)


# ----------------------------------------------------------------------------------------------
# Can an instance be simulated at all? (user ranges, before `sample-envs` writes them)

PROBE_STEPS = 300  # per probed instance, reset when an episode ends


def simulation_fault(family: EnvFamily, params: Mapping[str, float], physics: str = DEFAULT_PHYSICS,
                     steps: int = PROBE_STEPS, seed: int = 0) -> str | None:
    """Why an instance cannot be simulated, or None: `steps` steps of seeded random actions, failing on
    NaN or infinite observations or rewards, or on the simulator raising (Box2D refusing a degenerate
    body). A training run would fail the same way, later and with less said."""
    env = None
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        # NumPy's overflow warnings (their result is checked), gymnasium's passive checker on odd states
        warnings.simplefilter("ignore")
        try:
            env = family.make(params, physics)
            plan = ActionPlan.draw(env.action_space, steps, seed)
            obs, _ = env.reset(seed=seed)
            for i in range(steps + 1):
                if not np.all(np.isfinite(_flat(env, obs))):
                    return f"gives NaN or infinite observations after {i} steps"
                if i == steps:
                    return None
                obs, reward, terminated, truncated, _ = env.step(plan.action(i, env.action_space))
                if not math.isfinite(float(reward)):
                    return f"gives a NaN or infinite reward after {i + 1} steps"
                if terminated or truncated:
                    obs, _ = env.reset()
        except UserError:
            raise
        except Exception as e:  # noqa: BLE001 - the simulator's own refusal, whatever its type
            first = str(e).splitlines()[0][:120] if str(e) else ""
            return f"fails ({type(e).__name__}{': ' + first if first else ''})"
        finally:
            if env is not None:
                env.close()
    return None


def probe_ranges(family: EnvFamily, ranges: Mapping[str, tuple[float, float]], names: Sequence[str],
                 physics: str = DEFAULT_PHYSICS) -> None:
    """Refuse user-given ranges (`names`) where the simulation fails: all of them at their middles, then
    each at its low and at its high bound with the others at their middles, then all at their lows and
    all at their highs (two tiny masses fail together, not apart). Corners, not every instance between
    them: the family's own ranges need no probe, and a run still fails with its reason."""
    mid = {p.name: ranges[p.name][0] / 2 + ranges[p.name][1] / 2 for p in family.params}  # no overflow
    changes = [{n: mid[n] for n in names}] + [{n: ranges[n][end]} for n in names for end in (0, 1)]
    if len(names) > 1:
        changes += [{n: ranges[n][end] for n in names} for end in (0, 1)]
    tried: set[tuple] = set()
    for i, change in enumerate(changes):
        params = {**mid, **change}
        key = tuple(params.values())
        if key in tried:
            continue
        tried.add(key)
        why = simulation_fault(family, params, physics)
        if why is None:
            continue
        own = simulation_fault(family, at(family, 0.5), physics)
        if own is not None:  # not the range's fault: the probe itself, or the family, is broken
            raise UserError(f"{family.name}: the simulation {own} even at the middle of the family's own ranges")
        where = ", ".join(f"{k}={v:g}" for k, v in change.items())
        others = ("the middle of its range" if len(names) == 1 else "the middles of their ranges") if i == 0 \
            else "the other parameters at their ranges' middles"
        raise UserError(f"--range: at {where} ({others}) the simulation {why} under seeded random actions: "
                        f"no run could train there; narrow the range")


def is_plugin(family: EnvFamily) -> bool:
    """Whether `family` is a plugin's: its env and `apply` are not the tool's code, so its instances are
    probed inside its ranges too."""
    from multipolar_cli.envs import FAMILIES

    return not FAMILIES.registration(family.name).builtin


def check_instance(family: EnvFamily, params: Mapping[str, float], physics: str, label: str) -> None:
    """Refuse an instance where the simulation fails (`simulation_fault`): outside the family's own ranges
    (a file written or edited by other means than `sample-envs`, which probes what it writes), and any
    instance of a plugin's family. A built-in family inside its ranges is not probed."""
    try:
        family.check_params(params)  # (a zoo file's own instance is data too: its parameters may be any)
    except UserError as e:
        raise UserError(f"{label}: {e}") from None
    outside = {p.name: params[p.name] for p in family.params if not p.low <= params[p.name] <= p.high}
    if not outside and not is_plugin(family):
        return
    why = simulation_fault(family, params, physics)
    if why is not None:
        where = ", ".join(f"{k}={v:g}" for k, v in outside.items())
        at_ = f" at {where} (outside {family.name}'s ranges)" if outside else \
            f" inside {family.name}'s own ranges (the family, a plugin, cannot simulate it)"
        raise UserError(f"{label}:{at_} the simulation {why} under seeded random actions: no run could train on it")
