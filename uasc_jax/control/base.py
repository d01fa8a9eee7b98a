"""The controller interface the rollout composes with the environment.

A controller is a set of pure functions, one per rate of Table I, over its own state pytree and a
parameter pytree (everything the paper tunes lives in `params`, nothing in globals):

* `init(params, m, es) -> cs`
* `plan(params, m, cs, es) -> cs`        50 Hz  (shared control: intent, authority, command)
* `update(params, m, cs, es) -> cs`      100 Hz (gait schedule, footholds)
* `act(params, m, cs, es) -> (tau, cs)`  500 Hz (whole-body control / joint loop)
* `record(cs) -> pytree`                 what the rollout stores at 50 Hz
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class Controller(Protocol):
    def init(self, params: Any, m: Any, es: Any) -> Any: ...

    def plan(self, params: Any, m: Any, cs: Any, es: Any) -> Any: ...

    def update(self, params: Any, m: Any, cs: Any, es: Any) -> Any: ...

    def act(self, params: Any, m: Any, cs: Any, es: Any) -> tuple[jax.Array, Any]: ...

    def record(self, cs: Any) -> Any: ...
