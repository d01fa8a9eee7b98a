"""The uncertainty-adaptive shared controller (paper Algorithm 1) wrapping the locomotion layer,
and the five methods of Table II and the ablation variants of Table III as values of its parameters.

50 Hz `plan` (one jit-able, vmap-able, differentiable function of `SharedParams`):

  1-2  the intent ensemble over a 16-sample window of o_k, kept in the controller state as a ring
       buffer of each sample's GRU gate inputs (encoded once, when the sample arrives)
       (eqs. 7-13); the confidence gamma (eqs. 14-16) is 0 until 16 valid samples exist
  3    gamma (eqs. 14-16)
  4    m_k (eq. 20) from the local map and the robot's state, eta_k (eq. 21)
  5    u_h* = Phi(v_d, w_d, mu, x_r) (eq. 17) -- or the force mapping for FOG/FASC -- and
       u_r* (eqs. 18-19, `robot_safe.robot_safe_command`)
  6    alpha (eq. 23), its filter (eq. 24), disagreement (eq. 25), effective authority (eq. 26)
  7-11 the critical set (eq. 28) -> `safe_command`, else the blend (eq. 27)

gamma and eta go on to the gait (eqs. 30-31) and the admittance (eq. 40). The controller reads a
`SensorView` only (F/T, the person tracker, o_k, the local map, the robot's own state).

Methods (`METHODS`) and Table III variants (`VARIANTS`) are `MethodParams` values (numbers, not
flags: one compiled rollout runs a batch that mixes them) plus the intent network variant:

  method          u_h*          authority            critical set  eta, gamma -> locomotion  footholds
  FOG             force map     1 (u = u_h*)         no            no (gamma 1, eta 0)       terrain-aware
  FASC            force map     constant alpha_c     yes           eta only (gamma 1)        terrain-aware
  MSC-w/o-UA      Phi (intent)  constant alpha_c     yes           eta only (gamma 1)        terrain-aware
  UASC-w/o-TFA    Phi (intent)  eqs. (23)-(26)       yes           both                      nominal (eq. 34)
  Ours            Phi (intent)  eqs. (23)-(26)       yes           both                      terrain-aware

Table III is a cumulative chain in which terrain-aware footholds are the last component added:
force_only / force_motion / force_motion_context use that intent network under constant authority
with nominal footholds; +uncertainty_adaptation switches to eqs. (23)-(26) (the same controller as
UASC-w/o-TFA; the paper's rows for the two differ, 93.3 % vs 86.7 % success); full is Ours.
The constant authorities and FOG's force gain come from `train/tune_baselines.py` (a sweep that
maximises each baseline's own success rate on tuning seeds), stored in `BASELINE_PARAMS_JSON`.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
from flax import struct

from uasc_jax.config import MANEUVERS, ConfigError
from uasc_jax.control import authority as au
from uasc_jax.control import monitor as mon
from uasc_jax.control import robot_safe as rs
from uasc_jax.control import wbc
from uasc_jax.control.guidance import COMMAND_LIMITS, ForceFollowParams, force_follow_params, force_following
from uasc_jax.control.locomotion import LocomotionController, LocoParams, LocoState, loco_params
from uasc_jax.envs import robot
from uasc_jax.envs.sensors import OBS_DIM, NormStats, biquad_step, butterworth2, normalize
from uasc_jax.models.baselines import axis_class
from uasc_jax.models.confidence import ConfidenceParams, confidence_params, ensemble_intent
from uasc_jax.models.intent import (
    WINDOW,
    IntentNet,
    ensemble_from_gate_inputs,
    ensemble_gate_inputs,
    variant_modalities,
)
from uasc_jax.numerics import real, safe_norm, to_heading

BASELINE_PARAMS_JSON = os.path.join(os.path.dirname(__file__), "baseline_params.json")
_FT_DISTRUSTED = jnp.asarray([f in ("ft_frozen", "ft_rail", "ft_jump", "ft_dynamics") for f in mon.FLAGS])
SAFE_SPEED_MS = 0.5  # |v| cap of the conservative safe command (m/s): the rough-terrain speed limit
K_YIELD = 0.015  # safe command's compliance to the handle force (m/s per N): 33 N -> 0.5 m/s


@struct.dataclass
class MethodParams:
    """Which parts of Algorithm 1 a method uses (each 0 or 1, alpha_const in [0, 1])."""

    intent_command: jax.Array  # 1: u_h* = Phi of the intent estimate (eq. 17); 0: the force mapping
    adaptive: jax.Array  # 1: authority of eqs. (23)-(26); 0: the constant alpha_const
    alpha_const: jax.Array  # constant authority of FOG (1), FASC and MSC-w/o-UA
    critical_set: jax.Array  # 1: the critical set (eq. 28) replaces the command by u_safe
    risk_to_locomotion: jax.Array  # 1: eta goes to the gait (eqs. 30-31) and the admittance (eq. 40)
    admittance_gamma: jax.Array  # 1: the admittance's K_a (eq. 40) scales with the live gamma; 0: gamma = 1


def method_params(intent_command=1.0, adaptive=1.0, alpha_const=1.0, critical_set=1.0,
                  risk_to_locomotion=1.0, admittance_gamma=None) -> MethodParams:
    """`admittance_gamma` defaults to `adaptive`: the methods with the adaptive law use the live gamma in
    eq. (40), the constant-authority ones gamma = 1 (the paper gives eq. 40 for its own method only; the
    authority sweep runs the other reading for both)."""
    if admittance_gamma is None:
        admittance_gamma = adaptive
    return MethodParams(*(jnp.asarray(x, jnp.float32) for x in (intent_command, adaptive, alpha_const, critical_set,
                                                                  risk_to_locomotion, admittance_gamma)))


@struct.dataclass
class SharedParams:
    """Everything Algorithm 1 and the locomotion layer use: one pytree (vmap over it to sweep)."""

    loco: LocoParams
    intent: dict  # ensemble parameters, stacked [E, ...]
    norm: NormStats
    conf: ConfidenceParams  # eq. (16): lambda_H, lambda_sigma
    auth: au.AuthorityParams  # eqs. (21)-(28)
    human: au.HumanCommandParams  # eq. (17)
    safe: rs.RobotSafeParams  # eqs. (18)-(19)
    force: ForceFollowParams  # the force mapping of FOG and FASC
    method: MethodParams
    monitor: mon.MonitorParams  # the fault monitor's thresholds and degraded modes (`control.monitor`)


# method -> (intent network variant, MethodParams fields, terrain-aware footholds)
_TABLE2 = {
    "FOG": ("full", dict(intent_command=0.0, adaptive=0.0, alpha_const=1.0, critical_set=0.0,
                         risk_to_locomotion=0.0), 1.0),
    "FASC": ("full", dict(intent_command=0.0, adaptive=0.0, critical_set=1.0, risk_to_locomotion=1.0), 1.0),
    "MSC-w/o-UA": ("full", dict(intent_command=1.0, adaptive=0.0, critical_set=1.0, risk_to_locomotion=1.0), 1.0),
    "UASC-w/o-TFA": ("full", dict(intent_command=1.0, adaptive=1.0, critical_set=1.0, risk_to_locomotion=1.0), 0.0),
    "Ours": ("full", dict(intent_command=1.0, adaptive=1.0, critical_set=1.0, risk_to_locomotion=1.0), 1.0),
}
METHODS = tuple(_TABLE2)
_CONST = dict(intent_command=1.0, adaptive=0.0, critical_set=1.0, risk_to_locomotion=1.0)
_TABLE3 = {
    "force_only": ("force_only", _CONST, 0.0),
    "force_motion": ("force_motion", _CONST, 0.0),
    "force_motion_context": ("full", _CONST, 0.0),
    "uncertainty_adaptation": ("full", dict(_CONST, adaptive=1.0), 0.0),
    "full": ("full", dict(_CONST, adaptive=1.0), 1.0),
}
VARIANTS = tuple(_TABLE3)
# which constant authority a configuration uses (tuned per baseline by train/tune_baselines.py)
_ALPHA_KEY = {"FASC": "FASC", "MSC-w/o-UA": "MSC-w/o-UA", "force_only": "MSC-w/o-UA",
              "force_motion": "MSC-w/o-UA", "force_motion_context": "MSC-w/o-UA"}


def configuration(name: str):
    """(intent variant, MethodParams kwargs, terrain_aware) of a method or Table III variant."""
    table = {**_TABLE2, **_TABLE3}
    if name not in table:
        raise ConfigError(f"method={name!r} is not allowed: expected one of {list(METHODS)} or the Table III "
                          f"variants {list(VARIANTS)}")
    return table[name]


def load_baseline_params(path: str = BASELINE_PARAMS_JSON) -> dict:
    """The swept baseline parameters: {"fog_gain": k, "alpha_const": {"FASC": a, "MSC-w/o-UA": a}}.
    Missing file: the untuned defaults (gain 1, alpha 0.6), flagged "tuned": False."""
    if not os.path.isfile(path):
        return {"fog_gain": 1.0, "alpha_const": {"FASC": 0.6, "MSC-w/o-UA": 0.6}, "tuned": False}
    try:
        with open(path) as f:
            p = json.load(f)
        float(p["fog_gain"])
        float(p["alpha_const"]["FASC"])
        float(p["alpha_const"]["MSC-w/o-UA"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path}: malformed baseline parameters ({e})") from None
    return p


def shared_params(name: str, model, baseline: dict | None = None, **method_overrides) -> SharedParams:
    """The parameter pytree of method / variant `name` with the intent model `model`
    (`checkpoint.IntentModel`, its variant must be the configuration's)."""
    variant, mkw, tfa = configuration(name)
    if model.variant != variant:
        raise ConfigError(f"method {name!r} needs the {variant!r} intent model, got {model.variant!r}")
    baseline = load_baseline_params() if baseline is None else baseline
    mkw = dict(mkw)
    if name in _ALPHA_KEY:
        mkw["alpha_const"] = float(baseline["alpha_const"][_ALPHA_KEY[name]])
    mkw.update(method_overrides)
    ff = force_follow_params()
    if name == "FOG":
        g = float(baseline["fog_gain"])
        ff = ff.replace(k_f=ff.k_f * g, k_tau=ff.k_tau * g)
    lp = loco_params()
    return SharedParams(
        loco=lp.replace(terrain_aware=jnp.asarray(tfa, real())), intent=model.params, norm=model.norm,
        conf=confidence_params(), auth=au.authority_params(), human=au.human_command_params(),
        safe=rs.robot_safe_params(), force=ff, method=method_params(**mkw), monitor=mon.monitor_params())


@jax.jit
def _stack(*ps):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)


@jax.jit
def _take(p, rows):
    return jax.tree_util.tree_map(lambda x: x[rows], p)


def stack_params(ps: list, rows=None) -> SharedParams:
    """[B] parameter pytrees -> one with a leading batch axis (vmap in_axes 0); with `rows` (int [N]),
    the pytree of the rows ps[rows[0]], ps[rows[1]], ... (each distinct pytree stacked once). One
    compiled program for the whole tree (stacking leaf by leaf compiled one per leaf shape: seconds)."""
    out = _stack(*ps)
    return out if rows is None else _take(out, jnp.asarray(rows, jnp.int32))


@struct.dataclass
class SharedState:
    loco: LocoState
    xbuf: jax.Array  # [E, WINDOW, 3, GRU_UNITS] ring buffer of the window's GRU gate inputs, oldest at `head`
    head: jax.Array  # the slot of the oldest sample, where the next one is written (int32)
    n_valid: jax.Array  # consecutive valid samples in the buffer (<= WINDOW)
    alpha_bar: jax.Array  # eq. (24) filter state
    u_prev: jax.Array  # [3] last command
    u_h: jax.Array  # [3] diagnostics of the last tick
    u_r: jax.Array
    gamma: jax.Array
    eta: jax.Array
    alpha: jax.Array
    alpha_eff: jax.Array
    critical: jax.Array
    fault: jax.Array  # a non-finite reading this tick
    v_d: jax.Array
    w_d: jax.Array
    mu: jax.Array  # [5] maneuver posterior of the method's own estimate
    cues: jax.Array  # [5] the normalised risk cues of eq. (21)
    f_norm: jax.Array  # |f_int| the critical set saw (N)
    d_stab: jax.Array  # d_stab the risk and the critical set saw (m)
    mon: mon.MonitorState  # the fault monitor (flags, degraded mode)
    inputs: PlanInputs | None = None  # the last tick's inputs (SharedController(record_inputs=True) only)


def safe_command(ft: jax.Array) -> jax.Array:
    """The conservative safe command of the critical set (eq. 28): no yaw, a slow planar yield to the
    handle force (K_YIELD m/s per N in the sensor frame, at most SAFE_SPEED_MS): a robot under a
    strong pull or push, on risky ground or a critical margin neither pushes on nor resists; it
    stands when nobody pulls, and the critical state ends as the force falls. A non-finite force
    component counts as 0 (all non-finite: the stop [0, 0, 0])."""
    f = jnp.where(jnp.isfinite(ft[:2]), ft[:2], 0.0)
    v = K_YIELD * f
    v = v * jnp.minimum(1.0, SAFE_SPEED_MS / (safe_norm(v) + 1e-9))
    return jnp.concatenate([v, jnp.zeros(1)])


RISK_AHEAD_M = 0.45  # the terrain risk cues read the map up to about this far ahead of the base (m)
RISK_RAMP_M = 0.1  # ... with a weight that falls from 1 to 0 over this width around RISK_AHEAD_M (one map cell)


def risk_window(x: jax.Array) -> jax.Array:
    """The share in [0, 1] of a map cell at x ahead of the base (robot yaw frame, m) in the terrain cues
    of eq. (20): 1 up to RISK_AHEAD_M - RISK_RAMP_M / 2, 0 from RISK_AHEAD_M + RISK_RAMP_M / 2, linear
    between (0.5 on the edge). A hard edge would sit on a map column at every map tick and count it or
    not by rounding, a step in the closed loop's cost at no scale of the parameters; the ramp makes the
    cues continuous in the base pose. A non-finite x (a corrupt map) gets 0."""
    w = jnp.clip((RISK_AHEAD_M + 0.5 * RISK_RAMP_M - x) / RISK_RAMP_M, 0.0, 1.0)
    return jnp.where(jnp.isfinite(x), w, 0.0)


@struct.dataclass
class PlanInputs:
    """Everything Algorithm 1 reads at one 50 Hz tick: the sensors' readings (the deployment
    runtime's inputs, `uasc_jax.deploy`). Map fields are M_k of eq. (33), [C, C]."""

    obs: jax.Array  # [OBS_DIM] o_k (eq. 5), raw
    ft: jax.Array  # [6] filtered F/T wrench, sensor (base) frame (N, N m)
    x_r: jax.Array  # [5] person tracker's relative state (eq. 4)
    map_h: jax.Array  # [C, C] height relative to the ground under the base (m)
    map_slope: jax.Array  # [C, C] slope (rad)
    map_rho: jax.Array  # [C, C] traversability in [0, 1]
    map_occupancy: jax.Array  # [C, C] occupancy in [0, 1]
    map_xy: jax.Array  # [C, C, 2] cell centres relative to the base, robot yaw frame (m)
    d_stab: jax.Array  # support margin on the feet's actual contacts (m), from the locomotion layer


def plan_inputs(view, d_stab) -> PlanInputs:
    """The tick's PlanInputs from a SensorView: the map cells moved into the robot yaw frame."""
    d = view.robot
    yaw = robot.yaw(d)
    cells = to_heading(view.tmap.xy - robot.base_pos(d)[:2], yaw)
    mp = view.tmap
    return PlanInputs(obs=view.obs, ft=view.ft, x_r=view.x_r, map_h=mp.h, map_slope=mp.s, map_rho=mp.rho,
                      map_occupancy=mp.o, map_xy=cells, d_stab=jnp.asarray(d_stab, real()))


def loco_view(ms: mon.MonitorState, view):
    """The view the locomotion layer gets: once the monitor distrusts the F/T (frozen, railed, jumping),
    no handle wrench (its gait, footholds, brace and interaction feedforward would answer a phantom force:
    a channel railed at 200 N felled the robot); otherwise exactly the sensors' view."""
    bad = jnp.any(ms.flags & _FT_DISTRUSTED)
    return view.replace(ft=jnp.where(bad, 0.0, view.ft), ft_dot=jnp.where(bad, 0.0, view.ft_dot))


def sanitize_inputs(inp: PlanInputs, map_ok) -> PlanInputs:
    """The tick's inputs with the map cells that are not finite in every layer (`map_ok` False: no sensor
    return) as unknown ground, the worst the risk cues and u_r* can see: height 0, slope 0.5 rad,
    traversability 0, occupied (`monitor.UNKNOWN_CELL`). Finite maps pass exactly as they were."""
    bad, u = ~map_ok, mon.UNKNOWN_CELL
    return inp.replace(map_h=jnp.where(bad, u["h"], inp.map_h), map_slope=jnp.where(bad, u["s"], inp.map_slope),
                       map_rho=jnp.where(bad, u["rho"], inp.map_rho),
                       map_occupancy=jnp.where(bad, u["o"], inp.map_occupancy))


def map_risk_inputs(inp: PlanInputs) -> jax.Array:
    """m_k (eq. 20) from the local map and the robot state. The terrain terms describe the ground the
    robot stands on and its next steps, the map cells up to about RISK_AHEAD_M ahead of the base (robot
    yaw frame, weighted by `risk_window`; the map reaches 0.75 m ahead, so a rough patch counts from
    about one stride before the feet reach it): relief max(w h) - min(w h) (m; h is relative to the
    ground under the base), the w-weighted mean slope (rad) and traversability. Then the clearance from
    the base to the nearest occupied cell of the whole map (m; 1 m when none is mapped), and the
    support margin d_stab (m)."""
    w = risk_window(inp.map_xy[..., 0])
    n = jnp.maximum(jnp.sum(w), 1.0)
    wh = jnp.where(w > 0, w * inp.map_h, 0.0)
    dh = jnp.max(wh) - jnp.min(wh)
    dist = safe_norm(inp.map_xy, axis=-1)
    d_obs = jnp.min(jnp.where(inp.map_occupancy > 0.5, dist, 1.0))
    return au.risk_descriptor(dh, jnp.sum(jnp.where(w > 0, w * inp.map_slope, 0.0)) / n,
                              jnp.sum(jnp.where(w > 0, w * inp.map_rho, 0.0)) / n, d_obs, inp.d_stab)


def safe_inputs(inp: PlanInputs, ft, x_r, u_prev, u_h) -> rs.SafeInputs:
    """u_r*'s inputs; the robot's own velocity estimate is the context xi's last three elements; u_h the
    tick's human-oriented command (J_prog's target where `RobotSafeParams.prog_to_uh` > 0)."""
    v_robot = jnp.where(jnp.isfinite(inp.obs[-3:]), inp.obs[-3:], 0.0)
    return rs.SafeInputs(x_r=x_r, f_int=ft[:2], v_robot=v_robot, cells=inp.map_xy, occupancy=inp.map_occupancy,
                         rho=inp.map_rho, slope=inp.map_slope, d_stab=inp.d_stab, u_prev=u_prev,
                         u_h=u_h)


def force_intent(ft: jax.Array, u_f: jax.Array):
    """The force-derived intent estimate of FOG and FASC (for acc_mu): speed |u_f,xy|, yaw rate
    u_f,z and the class of the force's dominant planar axis (forward/backward/leftward/rightward;
    an S-bend reads as forward). Returns (v, w, one-hot mu [5])."""
    cls = axis_class(ft[0], ft[1], xp=jnp)  # the force rule's axis classes (models.baselines)
    return safe_norm(u_f[:2]), u_f[2], jax.nn.one_hot(cls, len(MANEUVERS))


class SharedController:
    """Algorithm 1 at 50 Hz over the locomotion layer (100 / 500 Hz). `variant` is the intent
    network's (its modalities fix the parameter structure); everything else is in `SharedParams`."""

    def __init__(self, env, variant: str = "full", smooth: bool = False, record_inputs: bool = False):
        self.env = env
        self.variant = variant
        # record_inputs: every tick's PlanInputs go into the records (deployment replay, eval/replay.py)
        self.record_inputs = record_inputs
        self.net = IntentNet(modalities=variant_modalities(variant))
        self.control_hz = float(env.cfg.rates.control_hz)
        # the F/T's own low-pass (the sensor's datasheet filter), run on the dynamics' handle force so the
        # monitor compares like with like (ft_dynamics)
        self.sensor_dt = 1.0 / float(env.cfg.rates.sensor_hz)
        self.ft_filter = butterworth2(env.cfg.sensors.ft_cutoff_hz, float(env.cfg.rates.sensor_hz))
        # smooth: the soft-argmin foothold selection (differentiable through the footholds)
        self.loco = LocomotionController(env, terrain_aware=True, smooth=smooth)

    def init(self, params: SharedParams, m, view, rng=None) -> SharedState:
        z = jnp.zeros(())
        return SharedState(
            loco=self.loco.init(params.loco, m, view), xbuf=self.empty_window(params), head=jnp.zeros((), jnp.int32),
            n_valid=jnp.zeros((), jnp.int32), alpha_bar=params.auth.alpha_min, u_prev=jnp.zeros(3),
            u_h=jnp.zeros(3), u_r=jnp.zeros(3), gamma=z, eta=z, alpha=z, alpha_eff=z,
            critical=jnp.zeros((), bool), fault=jnp.zeros((), bool), v_d=z, w_d=z,
            mu=jnp.full(len(MANEUVERS), 1.0 / len(MANEUVERS)), cues=jnp.zeros(5), f_norm=z, d_stab=z,
            mon=mon.init_state(OBS_DIM, view.tmap.h.shape),
            inputs=plan_inputs(view, jnp.zeros(())) if self.record_inputs else None,
        )

    def gate_inputs(self, params: SharedParams, obs):
        """The per-sample part of the intent network (encoders and GRU input transforms, eqs. 7-10;
        `intent.member_gate_inputs`) of one raw o_k [OBS_DIM] -> [E, 3, GRU_UNITS]."""
        return ensemble_gate_inputs(params.intent, normalize(params.norm, obs), self.net.modalities)

    def empty_window(self, params: SharedParams):
        """The ring buffer before any sample: every slot holds o_k = 0 (as a zero-filled window of raw
        readings would); gamma is 0 until WINDOW valid samples replace them."""
        x0 = self.gate_inputs(params, jnp.zeros(OBS_DIM, real()))
        return jnp.repeat(x0[:, None], WINDOW, axis=1)

    def intent(self, params: SharedParams, xbuf, head):
        """Steps 1-3: (v_d, w_d, mu, gamma) of the ensemble over the window, from its buffered gate
        inputs (the recurrence and heads only; the window's samples were encoded as they came), read
        from the ring buffer's slot `head` (the oldest) on."""
        v, w, logits = ensemble_from_gate_inputs(params.intent, xbuf, start=head)
        return ensemble_intent(params.conf, v, w, logits)

    def plan(self, params: SharedParams, m, cs: SharedState, view) -> SharedState:
        inp = plan_inputs(view, cs.loco.d_stab_contact)  # raw: the monitor sees the map's holes
        cs = self.tick(params, cs, inp)
        if self.record_inputs:
            cs = cs.replace(inputs=inp)
        # gamma and eta to the gait (eqs. 30-31) and the admittance (eq. 40)
        mp = params.method
        g_loco = mp.admittance_gamma * cs.gamma + (1.0 - mp.admittance_gamma)
        e_loco = mp.risk_to_locomotion * cs.eta
        return cs.replace(loco=self.loco.set_authority_inputs(self.loco.command(cs.loco, cs.u_prev), g_loco, e_loco))

    def tick(self, params: SharedParams, cs: SharedState, inp: PlanInputs) -> SharedState:
        """Algorithm 1 for one 50 Hz tick on the sensors' readings alone (what `uasc_jax.deploy`
        reproduces in NumPy): the new command is `u_prev` of the returned state."""
        mp = params.method
        ap = params.auth
        # the fault monitor on the raw readings (control.monitor), then the map's unknown cells as worst ground
        map_ok = jnp.isfinite(inp.map_h) & jnp.isfinite(inp.map_slope) & jnp.isfinite(inp.map_rho) & jnp.isfinite(
            inp.map_occupancy)
        ms = mon.tick(params.monitor, cs.mon, inp.obs, inp.x_r, inp.map_h, jnp.all(map_ok))
        inp = sanitize_inputs(inp, map_ok)
        # ring buffer; a non-finite reading is not stored, restarts the valid count and is critical
        fault = ~(jnp.all(jnp.isfinite(inp.obs)) & jnp.all(jnp.isfinite(inp.ft)) & jnp.all(jnp.isfinite(inp.x_r)))
        # (the new sample's gate inputs from finite values only: a NaN in the branch jnp.where drops
        # would still reach the gradient)
        x_new = self.gate_inputs(params, jnp.where(fault, 0.0, inp.obs))
        # the new sample replaces the oldest in place (one slot written, not the window shifted: at 16 384
        # envs the shift copied 1 GB a tick on the GPU); a faulty tick writes the slot's own value back
        slot = jnp.where(fault, jax.lax.dynamic_index_in_dim(cs.xbuf, cs.head, 1, keepdims=False), x_new)
        xbuf = jax.lax.dynamic_update_index_in_dim(cs.xbuf, slot, cs.head, 1)
        head = jnp.where(fault, cs.head, (cs.head + 1) % WINDOW)
        n_valid = jnp.where(fault, 0, jnp.minimum(cs.n_valid + 1, WINDOW))
        ft = jnp.where(jnp.isfinite(inp.ft), inp.ft, 0.0)
        x_r = jnp.where(jnp.isfinite(inp.x_r), inp.x_r, 0.0)
        v_d, w_d, mu_m, gamma = self.intent(params, xbuf, head)  # eqs. (7)-(16)
        gamma = jnp.where(n_valid >= WINDOW, gamma, 0.0)
        # human-oriented command: Phi of the intent (eq. 17) or the force mapping
        u_f = force_following(params.force, ft)
        u_phi = au.human_command(params.human, v_d, w_d, mu_m, x_r)
        u_h = mp.intent_command * u_phi + (1.0 - mp.intent_command) * u_f
        fv, fw, fmu = force_intent(ft, u_f)
        v_est = mp.intent_command * v_d + (1.0 - mp.intent_command) * fv
        w_est = mp.intent_command * w_d + (1.0 - mp.intent_command) * fw
        mu = mp.intent_command * mu_m + (1.0 - mp.intent_command) * fmu
        # risk (eqs. 20-21)
        cues = au.risk_cues(ap, map_risk_inputs(inp), ft[:3])
        eta = au.locomotion_risk(ap, cues)
        # robot-safe command (eqs. 18-19)
        u_r, _ = rs.robot_safe_command(params.safe, safe_inputs(inp, ft, x_r, cs.u_prev, u_h))
        # authority (eqs. 23-26), blend (eq. 27), critical set (eq. 28); a faulty reading is critical too
        u_safe = safe_command(inp.ft)
        u, alpha_bar, diag = au.shared_command(ap, u_h, u_r, u_safe, gamma, eta, cs.alpha_bar, ft[:3], inp.d_stab,
                                               adaptive=mp.adaptive, alpha_const=mp.alpha_const,
                                               use_critical=mp.critical_set > 0.5)
        crit = diag["critical"] | fault
        u = jnp.where(fault, u_safe, u)
        # degraded modes (control.monitor): robot-only authority (u_r*, the critical set still applies) or a
        # controlled stop from the last command
        u_ro = jnp.where(diag["critical"], u_safe, u_r)
        u_stop = mon.stop_command(params.monitor, cs.u_prev, 1.0 / self.control_hz)
        u = jnp.where(ms.mode == 2, u_stop, jnp.where(ms.mode == 1, u_ro, u))
        u = jnp.clip(u, -COMMAND_LIMITS, COMMAND_LIMITS)
        diag["alpha_eff"] = jnp.where(ms.mode > 0, 0.0, diag["alpha_eff"])
        return cs.replace(mon=ms,
            xbuf=xbuf, head=head, n_valid=n_valid, alpha_bar=alpha_bar, u_prev=u, u_h=u_h, u_r=u_r, gamma=gamma, eta=eta,
            alpha=diag["alpha"], alpha_eff=diag["alpha_eff"], critical=crit,
            fault=fault, v_d=v_est, w_d=w_est, mu=mu, cues=cues, f_norm=safe_norm(ft[:3]), d_stab=inp.d_stab,
        )

    def dynamics_reading(self, m, ms: mon.MonitorState, view):
        """(f_dyn [3], the low-pass state): the handle force the robot's dynamics imply
        (`wbc.dynamics_base_force`), in the F/T's frame, through the F/T's own low-pass."""
        d = view.robot
        R = d.xmat[self.env.ids.base_body]  # the kinematics of the same forward pass as qacc
        b, a = self.ft_filter
        return biquad_step(b, a, ms.dyn_z, R.T @ wbc.dynamics_base_force(m, d, self.env.ids))

    def update(self, params: SharedParams, m, cs: SharedState, view) -> SharedState:
        """100 Hz: the monitor's F/T checks (the F/T against the robot's dynamics included), the locomotion
        layer on the map with unknown cells as worst ground."""
        f_dyn, dyn_z = self.dynamics_reading(m, cs.mon, view)
        ms = mon.ft_sample(params.monitor, cs.mon.replace(dyn_z=dyn_z), view.ft, f_dyn, self.sensor_dt)
        view = loco_view(ms, view).replace(tmap=mon.sanitize_map(view.tmap))
        return cs.replace(loco=self.loco.update(params.loco, m, cs.loco, view), mon=ms)

    def act(self, params: SharedParams, m, cs: SharedState, view):
        tau, loco = self.loco.act(params.loco, m, cs.loco, loco_view(cs.mon, view))
        return tau, cs.replace(loco=loco)

    def record(self, cs: SharedState) -> dict:
        r = self.loco.record(cs.loco)
        r.update(u_h=cs.u_h, u_r=cs.u_r, gamma=cs.gamma, eta=cs.eta, alpha=cs.alpha, alpha_eff=cs.alpha_eff,
                 critical=cs.critical, fault=cs.fault, v_d=cs.v_d, w_d=cs.w_d, mu=cs.mu, cues=cs.cues,
                 max_tau=cs.loco.max_tau, u=cs.u_prev, f_norm=cs.f_norm, d_stab_seen=cs.d_stab,
                 mon_flags=cs.mon.flags, mon_mode=cs.mon.mode, mon_dyn_ema=cs.mon.dyn_ema)
        if self.record_inputs:
            r.update({f"in_{f.name}": getattr(cs.inputs, f.name) for f in dataclasses.fields(cs.inputs)})
            r["mon_ft_samples"] = jnp.stack([cs.mon.ft2, cs.mon.ft1])  # this tick's two 100 Hz F/T samples
            r["mon_dyn_samples"] = jnp.stack([cs.mon.dyn2, cs.mon.dyn1])  # ... and the dynamics' handle force
        return r
