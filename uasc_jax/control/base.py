"""The controller interface the rollout composes with the environment.

A controller is a set of pure functions, one per rate of Table I, over its own state pytree and a
parameter pytree (everything the paper tunes lives in `params`, nothing in globals). It reads a
`SensorView` (`uasc_jax.envs.guidance_env.SensorView`: sensor readings and the robot's own state),
never the environment state; `m` is the robot model (kinematics, the WBC's friction class):

* `init(params, m, view, rng) -> cs`
* `plan(params, m, cs, view) -> cs`        50 Hz  (shared control: intent, authority, command)
* `update(params, m, cs, view) -> cs`      100 Hz (gait schedule, footholds)
* `act(params, m, cs, view) -> (tau, cs)`  500 Hz (whole-body control / joint loop)
* `record(cs) -> pytree`                 what the rollout stores at 50 Hz
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class Controller(Protocol):
    def init(self, params: Any, m: Any, view: Any, rng: Any) -> Any: ...

    def plan(self, params: Any, m: Any, cs: Any, view: Any) -> Any: ...

    def update(self, params: Any, m: Any, cs: Any, view: Any) -> Any: ...

    def act(self, params: Any, m: Any, cs: Any, view: Any) -> tuple[jax.Array, Any]: ...

    def record(self, cs: Any) -> Any: ...
