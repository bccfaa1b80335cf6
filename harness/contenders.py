"""The contenders: one table from a controller's name to how it is built (`CONTROLLERS`).

Every entry returns a `continuum_bench.contracts.Controller` for an env. Contenders that need a
trained model get it from the evaluation cache (harness/cache.py), which trains it with its
default budget when missing:

    node      the paper's overall controller (hybrid law + obstacle escape) on the learned self-models
    node_mpc  sampling-based MPC over the same self-models with a two-view clearance barrier
    oracle_mpc  the node_mpc planner with the simulator as its model (slow)
    dvik      deep visual inverse kinematics (single-view CNN), the paper's baseline
    sac, ppo  stable-baselines3 policies on the goal-conditioned env
    oracle    the same law as node with the simulator's own one-period Jacobians (simulator only)
    broyden   the same law with a probed, Broyden-updated Jacobian (no model, no training)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from continuum_bench.contracts import Controller


@dataclass(frozen=True)
class ContenderContext:
    """What a factory may use: the env it will run in, the self-models (node only), the run's settings."""

    env: Any  # TendonRobotEnv
    models: Any  # SelfModels or None
    jacobian: str
    settings: Any  # EvalConfig: law, cache_dir, checkpoints, seed, n_samples
    log: Callable[[str], None]

    def base_px(self) -> np.ndarray:
        base = self.env.backend.base_pixels()
        return np.stack([base[v] for v in self.env.views])

    def law(self):
        from continuum_bench.control.hybrid import law_config

        return law_config(self.settings.law)


def _node(ctx: ContenderContext) -> Controller:
    from continuum_bench.control.obstacle import ObstacleAwareController

    return ObstacleAwareController(
        ctx.models, ctx.base_px(), replace(ctx.law(), jacobian=ctx.jacobian), control_dt_s=ctx.env.backend.control_dt_s
    )


def _node_mpc(ctx: ContenderContext) -> Controller:
    from continuum_bench.control.mpc import PredictiveController

    return PredictiveController(
        ctx.models, ctx.base_px(), replace(ctx.law(), jacobian=ctx.jacobian), control_dt_s=ctx.env.backend.control_dt_s
    )


def _oracle(ctx: ContenderContext) -> Controller:
    from continuum_bench.baselines.reference import OracleController
    from continuum_bench.envs.oracle import SimulatorJacobian

    return OracleController(
        SimulatorJacobian(ctx.env.backend), ctx.base_px(), ctx.law(), control_dt_s=ctx.env.backend.control_dt_s
    )


def _oracle_mpc(ctx: ContenderContext) -> Controller:
    from continuum_bench.baselines.reference import OraclePredictiveController
    from continuum_bench.envs.oracle import SimulatorJacobian, SimulatorRollout

    return OraclePredictiveController(
        SimulatorJacobian(ctx.env.backend),
        SimulatorRollout(ctx.env.backend),
        ctx.base_px(),
        ctx.law(),
        control_dt_s=ctx.env.backend.control_dt_s,
    )


def _broyden(ctx: ContenderContext) -> Controller:
    from continuum_bench.baselines.reference import BroydenController

    return BroydenController(ctx.base_px(), ctx.law(), control_dt_s=ctx.env.backend.control_dt_s)


def _dvik(ctx: ContenderContext) -> Controller:
    from continuum_bench.baselines.dvik import load_dvik
    from continuum_bench.harness.cache import ensure_dvik

    return load_dvik(ensure_dvik(ctx.settings, ctx.log))


def _rl(algo: str) -> Callable[[ContenderContext], Controller]:
    def build(ctx: ContenderContext) -> Controller:
        from continuum_bench.baselines.rl import load_rl_controller
        from continuum_bench.harness.cache import ensure_rl

        return load_rl_controller(ensure_rl(ctx.settings, algo, ctx.log), name=algo)

    return build


@dataclass(frozen=True)
class ContenderSpec:
    """One entry of CONTROLLERS."""

    build: Callable[[ContenderContext], Controller]
    uses_selfmodels: bool  # the factory needs the learned self-models (ctx.models)
    summary: str
    slow: bool = False  # minutes per episode: left out of `compare`'s default set
    takes_checkpoint: bool = True  # False: nothing trained to load (it uses the simulator or learns online)


CONTROLLERS: dict[str, ContenderSpec] = {
    "node": ContenderSpec(
        build=_node,
        uses_selfmodels=True,
        summary="the paper's method: hybrid law + obstacle escape on the learned self-models",
    ),
    "dvik": ContenderSpec(
        build=_dvik,
        uses_selfmodels=False,
        summary="deep visual inverse kinematics (single-view CNN), the paper's baseline",
    ),
    "sac": ContenderSpec(build=_rl("sac"), uses_selfmodels=False, summary="stable-baselines3 SAC policy"),
    "ppo": ContenderSpec(build=_rl("ppo"), uses_selfmodels=False, summary="stable-baselines3 PPO policy"),
    "oracle": ContenderSpec(
        build=_oracle,
        uses_selfmodels=False,
        summary="the same law with the simulator's one-period Jacobian (upper bound)",
        takes_checkpoint=False,
    ),
    "broyden": ContenderSpec(
        build=_broyden,
        uses_selfmodels=False,
        summary="the same law with a probed, Broyden-updated Jacobian (model-free)",
        takes_checkpoint=False,
    ),
    "node_mpc": ContenderSpec(
        build=_node_mpc,
        uses_selfmodels=True,
        summary="sampling-based MPC on the learned self-models with a two-view clearance barrier",
    ),
    "oracle_mpc": ContenderSpec(
        build=_oracle_mpc,
        uses_selfmodels=False,
        summary="the node_mpc planner with the simulator as its model (slow; separates planner from model)",
        slow=True,
        takes_checkpoint=False,
    ),
}
CONTROLLER_NAMES: tuple[str, ...] = tuple(CONTROLLERS)


def make_controller(name: str, models, env, jacobian: str = "fd", settings=None, log=print) -> Controller:
    """The contender `name` for `env`.

    Args:
        models: the self-models (used by contenders with `uses_selfmodels`), else None.
        jacobian: Jacobian mode of the self-models (control/jacobians.py JACOBIAN_MODES).
        settings: an EvalConfig (law, cache, checkpoints); default EvalConfig().

    Raises:
        ValueError: unknown name (the message lists the choices).
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; available: {', '.join(CONTROLLER_NAMES)}")
    if settings is None:
        from continuum_bench.harness.evaluate import EvalConfig

        settings = EvalConfig()
    return CONTROLLERS[name].build(
        ContenderContext(env=env, models=models, jacobian=jacobian, settings=settings, log=log)
    )
