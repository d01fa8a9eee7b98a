"""brax `Env` interface over the guidance environment, so brax's wrappers and trainers apply.

`step(state, action)` is one 50 Hz shared-control tick: `action` is the base command
u = [vx, vy, wz] (eq. 2) handed to the low-level controller, which then runs its 100 Hz and
500 Hz loops. The local map is refreshed every `control_per_map` ticks (a `lax.cond`; under
`vmap` both branches run, so prefer `uasc_jax.rollout` for throughput). `self.sys` is the
(unbatched) `mjx.Model`; brax's `DomainRandomizationVmapWrapper` swaps in per-env models.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

from uasc_jax.envs.guidance_env import EnvState, GuidanceEnv
from uasc_jax.envs.sensors import OBS_DIM
from uasc_jax.envs.terrain import TerrainBatch, batch_model
from uasc_jax.rollout import control_tick, init_controller


@struct.dataclass
class GuidancePipelineState:
    env: EnvState
    ctrl: object
    tick: jax.Array


class BraxGuidanceEnv(Env):
    def __init__(self, env: GuidanceEnv, ctrl, params):
        self.env = env
        self.ctrl = ctrl
        self.params = params
        self.sys = env.mx

    def reset(self, rng: jax.Array) -> State:
        es = self.env.reset(self.sys, rng)
        cs = init_controller(self.env, self.ctrl, self.params, self.sys, es)
        ps = GuidancePipelineState(env=es, ctrl=cs, tick=jnp.zeros((), jnp.int32))
        z = jnp.zeros(())
        return State(pipeline_state=ps, obs=es.obs, reward=z, done=z, metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        m = self.sys
        ps = state.pipeline_state
        es = jax.lax.cond(
            ps.tick % self.env.cfg.rates.control_per_map == 0,
            lambda e: self.env.perceive(m, e),
            lambda e: e,
            ps.env,
        )
        cs = self.ctrl.command(ps.ctrl, action)
        es, cs = control_tick(self.env, self.ctrl, self.params, m, es, cs, plan=False)
        v = es.obs[-3:]
        reward = -jnp.sum(jnp.abs(v - action))
        done = (es.fallen | es.collided | es.diverged).astype(jnp.float32)
        ps = GuidancePipelineState(env=es, ctrl=cs, tick=ps.tick + 1)
        return state.replace(pipeline_state=ps, obs=es.obs, reward=reward, done=done)

    @property
    def observation_size(self) -> int:
        return OBS_DIM

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "mjx"


def terrain_randomization(env: GuidanceEnv, tb: TerrainBatch):
    """A brax `randomization_fn`: per-env heights, friction and obstacles from a TerrainBatch."""

    def fn(sys):
        return batch_model(sys, env.ids, tb, env.cfg.terrain)

    return fn
