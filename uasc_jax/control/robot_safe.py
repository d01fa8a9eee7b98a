"""The robot-safe command u_r* (paper eqs. 18-19): a fixed number of projected-gradient steps on

    J_r(u) = w_p J_prog + w_s J_safe + w_f J_force + w_t J_terrain + w_c J_smooth     (eq. 19)

over the feasible command box, batched and differentiable (no external solver). Inputs are what the
robot's sensors give: the person tracker's x_r, the robot's own velocity estimate, the local map M_k
(cells relative to the base, robot yaw frame) and the support margin. Terms (u = [vx, vy, wz]):

  J_prog    keep up with the person: || u_xy - (v_person + k_r (r - r_nom)) ||^2 with the person's
            velocity v_person = v_robot + r_dot (from x_r): match them and hold the nominal distance.
            The paper does not say what "progress" aims at: `prog_to_uh` in [0, 1] moves the target
            from the tracked person (0, the default) to the human-oriented command u_h* (1). With
            `yaw_opt` > 0 it also has a yaw term yaw_opt (wz - k_psi Delta psi)^2 (turn toward the
            person's heading, the tracker's Delta psi of eq. 4; with prog_to_uh, toward u_h*'s yaw rate)
  J_safe    obstacle clearance and support margin: occupancy of the map cells around the point the
            command reaches in `horizon_s` (Gaussian kernel of width `kernel_m`), plus
            max(0, margin_target - d_stab)^2 / margin_target^2 x ||u_xy||^2 (slow down on a small margin)
  J_force   the handle force the command would cause through the arm's compliance: moving at u
            for horizon_s against the measured force f changes it by k_arm horizon_s (u - v_robot):
            || f_xy - k_arm horizon_s (u_xy - v_robot) ||^2 / f_scale^2 (a push is followed, a pull
            yielded to, until the predicted force is small)
  J_terrain the risk of the cells the command leads into, (1 - rho) + s / slope_max averaged over the
            kernel around the reached point, times ||u_xy||^2: speed into risky ground costs, standing
            does not (a cost of the reached cells alone would back the robot away from a rough patch
            ahead instead of slowing it down onto it; measured: u_r* < 0 before the rough section)
  J_smooth  || u - u_prev ||^2 (weighted like eq. 25's W_u)

Every term but J_smooth is planar by default (`yaw_opt` = 0): the solve starts from the last command,
so u_r*'s yaw rate is the last command's. `yaw_opt` = 1 gives u_r* a yaw it optimises: the yaw term
of J_prog, and the point the command reaches in horizon_s moves along the arc the yaw rate turns
(its chord, rotated by wz horizon_s / 2), so J_safe and J_terrain steer away from obstacles and rough
cells by turning as well as by slowing. The NumPy runtime (`uasc_jax.deploy`) implements the default
(yaw_opt = 0) and refuses an artifact that sets it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uasc_jax.control.authority import K_R, R_NOM_M
from uasc_jax.envs.operator import VELOCITY_LIMITS


@struct.dataclass
class RobotSafeParams:
    weights: jax.Array  # [5] w_p, w_s, w_f, w_t, w_c of eq. (19)
    limits: jax.Array  # [3] feasible box |vx|, |vy|, |wz|
    r_nom: jax.Array  # [2] nominal relative position of the person (m)
    k_r: jax.Array  # [2] relative-position correction (1/s)
    horizon_s: jax.Array  # look-ahead of the safety and terrain terms (s)
    kernel_m: jax.Array  # width of the map kernel (m)
    margin_target: jax.Array  # support margin below which the robot slows (m)
    k_arm: jax.Array  # arm stiffness assumed for J_force (N/m)
    f_scale: jax.Array  # force normaliser (N)
    slope_max: jax.Array  # slope normaliser (rad)
    w_u: jax.Array  # [3] smoothing weights
    step: jax.Array  # largest projected-gradient step length (`curvature_step`)
    radius: jax.Array  # trust region of one step (m/s, rad/s)
    prog_to_uh: jax.Array  # J_prog's target: 0 the tracked person (default), 1 the human-oriented u_h*
    yaw_opt: jax.Array  # 0: planar J_r (default); 1: J_prog's yaw term and the reached point on the yaw arc
    k_psi: jax.Array  # yaw rate per rad of the person's relative heading in J_prog's yaw term (1/s)
    iterations: int = struct.field(pytree_node=False, default=8)


def robot_safe_params(**overrides) -> RobotSafeParams:
    """Defaults: weights [0.5, 2, 1, 1, 1] (J_prog reads the tracker's noisy relative velocity, so it
    weighs less than the measured force); Table I's limits; look-ahead 0.5 s; kernel 0.15 m; margin
    target 0.06 m; k_arm 170 N/m (the population median); f_scale 38 N (f_crit); 8 steps of at most 0.2
    and 0.2 m/s each (the trust region kept every one of 512 random starts at or below its start cost,
    where 0.3 let one rise). The readings where the paper is silent: J_prog toward the tracked person
    (prog_to_uh 0), planar (yaw_opt 0; k_psi 1/s when on)."""
    p = dict(weights=jnp.asarray([0.5, 2.0, 1.0, 1.0, 1.0]), limits=jnp.asarray(VELOCITY_LIMITS),
             r_nom=jnp.asarray(R_NOM_M), k_r=jnp.asarray(K_R), horizon_s=0.5, kernel_m=0.15,
             margin_target=0.06, k_arm=170.0, f_scale=38.0, slope_max=0.5, w_u=jnp.asarray([1.0, 1.0, 0.5]),
             step=0.2, radius=0.2, prog_to_uh=0.0, yaw_opt=0.0, k_psi=1.0)
    iters = overrides.pop("iterations", 8)
    unknown = sorted(set(overrides) - set(p))
    if unknown:
        raise ValueError(f"robot_safe_params: unknown fields {unknown}; allowed: {sorted(p) + ['iterations']}")
    p.update(overrides)
    return RobotSafeParams(**{k: jnp.asarray(v, jnp.float32) for k, v in p.items()}, iterations=int(iters))


@struct.dataclass
class SafeInputs:
    """What u_r* depends on (all from sensors)."""

    x_r: jax.Array  # [5] tracker's relative state (eq. 4)
    f_int: jax.Array  # [2] measured handle force, planar, sensor (base) frame (N)
    v_robot: jax.Array  # [3] the robot's own velocity estimate (yaw frame)
    cells: jax.Array  # [C, C, 2] map cell centres relative to the base (robot yaw frame, m)
    occupancy: jax.Array  # [C, C] o of eq. (33)
    rho: jax.Array  # [C, C] traversability
    slope: jax.Array  # [C, C] slope (rad)
    d_stab: jax.Array  # support margin (m)
    u_prev: jax.Array  # [3] last command
    u_h: jax.Array  # [3] this tick's human-oriented command u_h* (J_prog's target when prog_to_uh > 0)


def reach_point(p: RobotSafeParams, u):
    """Where command u takes the base in horizon_s (robot yaw frame): horizon_s u_xy, rotated by
    yaw_opt wz horizon_s / 2 (the chord of the arc a constant yaw rate turns, to first order)."""
    th = p.yaw_opt * u[2] * p.horizon_s * 0.5
    c, s = jnp.cos(th), jnp.sin(th)
    x, y = p.horizon_s * u[0], p.horizon_s * u[1]
    return jnp.stack([c * x - s * y, s * x + c * y])


def _kernel(p: RobotSafeParams, inp: SafeInputs, u):
    reach = reach_point(p, u)
    d2 = jnp.sum((inp.cells - reach) ** 2, axis=-1)
    return jnp.exp(-d2 / (p.kernel_m**2))


def cost_terms(p: RobotSafeParams, inp: SafeInputs, u: jax.Array) -> jax.Array:
    """[5] J_prog, J_safe, J_force, J_terrain, J_smooth of eq. (19) at command u."""
    v_person = inp.v_robot[:2] + inp.x_r[2:4]
    target = (1.0 - p.prog_to_uh) * (v_person + p.k_r * (inp.x_r[:2] - p.r_nom)) + p.prog_to_uh * inp.u_h[:2]
    yaw_target = (1.0 - p.prog_to_uh) * p.k_psi * inp.x_r[4] + p.prog_to_uh * inp.u_h[2]
    j_prog = jnp.sum((u[:2] - target) ** 2) + p.yaw_opt * (u[2] - yaw_target) ** 2
    k = _kernel(p, inp, u)
    short = jnp.maximum(p.margin_target - inp.d_stab, 0.0) / p.margin_target
    j_safe = jnp.sum(k * inp.occupancy) + short**2 * jnp.sum(u[:2] ** 2)
    j_force = jnp.sum((inp.f_int - p.k_arm * p.horizon_s * (u[:2] - inp.v_robot[:2])) ** 2) / p.f_scale**2
    risk = jnp.sum(k * ((1.0 - inp.rho) + inp.slope / p.slope_max)) / (jnp.sum(k) + 1e-6)
    j_terr = risk * jnp.sum(u[:2] ** 2)
    j_smooth = jnp.sum((p.w_u * (u - inp.u_prev)) ** 2)
    return jnp.stack([j_prog, j_safe, j_force, j_terr, j_smooth])


def cost(p: RobotSafeParams, inp: SafeInputs, u: jax.Array) -> jax.Array:  # eq. (19)
    """J_r(u) (eq. 19)."""
    return jnp.dot(p.weights, cost_terms(p, inp, u))


def curvature_step(g, hg, step, radius):
    """The step length along -g that minimises J_r's quadratic model, |g|^2 / g^T H g, at most `step`
    (also where the curvature is negative) and moving the command at most `radius` (a trust region:
    the map kernels make J_r non-convex): |g|^2 / max(g^T H g, |g|^2 / step, |g|^3 / radius). 0 at g = 0."""
    g2 = jnp.sum(g * g)
    return g2 / jnp.maximum(jnp.maximum(jnp.sum(g * hg), g2 / step), g2 * jnp.sqrt(g2 + 1e-12) / radius + 1e-12)


def robot_safe_command(p: RobotSafeParams, inp: SafeInputs, u0: jax.Array | None = None):  # eq. (18)
    """u_r* = argmin_u J_r over the box (eq. 18): `p.iterations` projected-gradient steps from u0
    (default: the last command, projected), u <- clip(u - s g), each of the length s that minimises
    the quadratic model of J_r along the gradient (`curvature_step`; g^T H g from an exact
    Hessian-vector product), at most p.step. There is no accept/reject test: the result is a smooth
    function of the inputs (bar the box and the cap), so the NumPy runtime (`uasc_jax.deploy`)
    reproduces it to float32 rounding. Gradients treat each step's length as a constant. (A backtracking line search's decisions between candidates of
    nearly equal cost flipped with the summation order: jit and eager JAX differed by up to 2.6e-4 m/s.)
    Returns (u, J_r(u))."""
    lim = p.limits
    u = jnp.clip(inp.u_prev if u0 is None else u0, -lim, lim)
    grad = jax.grad(lambda v: cost(p, inp, v))

    def step(u, _):
        g = grad(u)
        _, hg = jax.jvp(grad, (u,), (g,))
        # the step length is a constant of the backward pass (its derivative would differentiate the
        # Hessian-vector product again: the closed-loop gradient tests took 1.6x as long)
        s = jax.lax.stop_gradient(curvature_step(g, hg, p.step, p.radius))
        return jnp.clip(u - s * g, -lim, lim), None

    u, _ = jax.lax.scan(step, u, None, p.iterations)
    return u, cost(p, inp, u)
