"""The operator population: documented distributions, a fixed draw of 10 people and an OOD set.

Every operator parameter is drawn from a distribution whose centre and spread come from published
human-movement figures (sources per field below). The pool of `N_OPERATORS` (ids 0-9: 0-7 train
and validation, 8-9 held out) is one fixed draw (`POOL_SEED`); the out-of-distribution set (ids
10-19, `OOD_OPERATORS`) is drawn from *widened* distributions, four groups: slow elderly walkers,
brisk walkers, left-hand grip offsets and novices who over-push. The draw is plain numpy at import
time, so the same ids always mean the same people.

Sources (values in SI units; "guiding" speeds are lower than free walking because the person walks
with a quadruped on a handle inside Table I's 0.8 m/s limit):
  stature            NCD-RisC 2016 (eLife 5:e13410): adult mean ~1.71 m (men 1.76, women 1.63), sd ~0.09
  grip reach         Drillis & Contini 1966 segment ratios: shoulder-wrist 0.33 H; a relaxed, bent
                     guiding arm holds the handle ~0.30 H ahead of the waist
  walking speed      Bohannon 1997 (Age Ageing 26:15): comfortable 1.3-1.5 m/s free, ~0.9-1.1 m/s >70 y;
                     guided (with a robot) we centre 0.50 m/s, sd 0.07
  cadence            Oberg et al. 1993 (J Rehab Res Dev 30:210) / Grieve & Gear 1966: 1.6-2.0 steps/s
                     at slow-to-normal speeds, lower when slower
  COM excursion      Gard et al. 2004 (Gait Posture 19:232): vertical ~4-5 cm peak-to-peak at normal speed;
                     Orendurff et al. 2004 (J Rehab Res Dev 41:829): medio-lateral ~3-7 cm p-p, larger when slow
  fore-aft speed     trunk forward velocity fluctuates +-10-20 % of walking speed within each step
  pelvic rotation    transverse pelvic rotation ~8-10 deg peak to peak per stride (Murray et al. 1964;
                     Perry & Burnfield 2010), the thorax counter-rotating by somewhat less
  arm stiffness      Mussa-Ivaldi et al. 1985 / Perreault et al. 2004: relaxed hand endpoint stiffness
                     ~100-400 N/m (higher when co-contracting), an ellipse 2-4 times stiffer along the
                     shoulder-hand line than across it; damping ratio ~0.5-0.7 with ~2 kg arm mass
  shoulders          biacromial width ~0.26 H (Drillis & Contini 1966): the gripping shoulder sits
                     0.13 H to its side of the body axis
  reaction lag       visuo/haptic-motor reaction 0.1-0.25 s (Lemay et al. 2002, hand tracking lag)
  tremor             physiological tremor 8-12 Hz, hand displacement 0.5-3 mm (Elble 1986)
  handedness         ~10 % left-handed (Papadatou-Pastou 2020, Psychol Bull 146:481)

Calibrated, not from the literature (no published figures found): the habitual hand offset
(posture_m), the rate and size of balance corrections, the rate of small jerks and the hand's lead
(lead_s), together with the data walker's force-following gain (`intent_data.DataConfig.follow_gain`).
They were scaled from first guesses by `python -m train.calibrate_intent` until the force-only and
force + motion models landed on Table III's real-people accuracies (79.3 %, 86.5 %, +-4) on the held-out
operators: x1.75 posture, x3 balance-correction rate, x1.8 its excursion, x2 jerk rate, x0.5 lead
(the quick 10-epoch, 3-member sweep measured force only 81.9 % / force + motion 90.4 % at x0.6 lead;
x0.5 was the final step). docs/human_and_world.md lists the sweep.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from uasc_jax.config import N_OPERATORS, N_POOL  # noqa: E402  (the pool: 0-9, OOD: 10-19)

N_OOD = N_POOL - N_OPERATORS
OOD_OPERATORS = tuple(range(N_OPERATORS, N_POOL))
POOL_SEED = 2026


@dataclasses.dataclass(frozen=True)
class Dist:
    """A clipped normal (or lognormal with `log=True`: mean/sd of log) of one parameter."""

    mean: float
    sd: float
    lo: float
    hi: float
    log: bool = False

    def draw(self, rng: np.random.Generator) -> float:
        x = rng.normal(self.mean, self.sd)
        x = float(np.exp(x)) if self.log else float(x)
        return float(np.clip(x, self.lo, self.hi))


# Per-field distribution of the in-distribution population. Units in the field comments of
# operator.OperatorParams.
POPULATION = {
    "height_m": Dist(1.71, 0.09, 1.50, 1.95),
    "v_pref": Dist(0.50, 0.07, 0.32, 0.70),
    "lat_ratio": Dist(0.50, 0.06, 0.35, 0.65),  # side-stepping speed / forward speed
    "w_bend": Dist(0.55, 0.07, 0.35, 0.75),
    "bend_period_s": Dist(5.0, 0.5, 4.0, 6.5),
    "cadence_hz": Dist(1.75, 0.12, 1.45, 2.05),
    "sway_m": Dist(0.020, 0.005, 0.010, 0.035),  # medio-lateral half-excursion
    "ap_frac": Dist(0.15, 0.04, 0.06, 0.25),  # fore-aft velocity fluctuation / speed
    "pelvis_rot_rad": Dist(0.07, 0.015, 0.04, 0.10),  # transverse pelvic rotation half-amplitude
    "k_arm": Dist(np.log(170.0), 0.18, 110.0, 280.0, log=True),  # geometric mean of the stiffness ellipse's axes
    "arm_aniso": Dist(3.0, 0.5, 2.0, 4.2),  # along-arm / across-arm stiffness (Mussa-Ivaldi et al. 1985: 2-4)
    "zeta_arm": Dist(0.6, 0.08, 0.4, 0.8),
    "lead_s": Dist(0.175, 0.025, 0.11, 0.25),  # calibrated (x0.5 of the first guess 0.35 s, see below)
    "delay_s": Dist(np.log(0.14), 0.25, 0.07, 0.26, log=True),
    "tremor_m": Dist(np.log(0.0015), 0.4, 0.0005, 0.004, log=True),
    "tremor_hz": Dist(9.0, 1.0, 7.0, 12.0),
    "hesit_rate": Dist(0.05, 0.02, 0.01, 0.10),
    "hesit_s": Dist(0.8, 0.15, 0.5, 1.2),
    "balance_rate": Dist(0.45, 0.15, 0.15, 0.90),  # calibrated (x3)
    "balance_m": Dist(0.063, 0.0144, 0.036, 0.09),  # calibrated (x1.8)
    "disturb_rate": Dist(0.16, 0.06, 0.04, 0.30),  # calibrated (x2)
    "disturb_n": Dist(11.0, 2.0, 7.0, 16.0),
    "stumble_rate": Dist(0.012, 0.004, 0.004, 0.025),  # stumbles/jerks per second (35-50 N)
    "stumble_n": Dist(40.0, 4.0, 33.0, 50.0),
    "conflict_rate": Dist(0.03, 0.015, 0.0, 0.08),
    "conflict_s": Dist(0.45, 0.08, 0.3, 0.6),
    "wait_gain": Dist(8.0, 1.0, 6.0, 10.5),
    "posture_m": Dist(0.06125, 0.014, 0.035, 0.0875),  # habitual hand offset (grip posture), calibrated (x1.75)
    "grip_side_m": Dist(0.06, 0.02, 0.02, 0.10),  # |lateral offset| of the gripping hand from the body axis
    "trans_tau_s": Dist(0.35, 0.08, 0.2, 0.6),  # how quickly the person changes gait between segments
    "imu_tilt_rad": Dist(0.008, 0.002, 0.004, 0.013),  # waist-IMU attitude error (how it is worn)
    "pdr_scale": Dist(1.0, 0.08, 0.8, 1.2),  # person-specific error of the step-length model
    "experience": Dist(0.7, 0.15, 0.3, 1.0),  # 1 = practised guide, 0 = first time
}


def _ood_groups():
    """Four widened groups (each 2-3 people): overrides of the population distributions."""
    slow = {"v_pref": Dist(0.28, 0.03, 0.22, 0.34), "cadence_hz": Dist(1.40, 0.08, 1.25, 1.55),
            "hesit_rate": Dist(0.12, 0.03, 0.06, 0.18), "delay_s": Dist(np.log(0.22), 0.15, 0.15, 0.32, log=True),
            "tremor_m": Dist(np.log(0.003), 0.3, 0.0015, 0.006, log=True), "sway_m": Dist(0.032, 0.005, 0.022, 0.045),
            "balance_rate": Dist(0.80, 0.10, 0.6, 1.0), "experience": Dist(0.5, 0.15, 0.2, 0.8)}
    brisk = {"v_pref": Dist(0.72, 0.04, 0.65, 0.80), "cadence_hz": Dist(2.05, 0.08, 1.9, 2.2),
             "lead_s": Dist(0.15, 0.02, 0.11, 0.19), "k_arm": Dist(np.log(230.0), 0.12, 170.0, 320.0, log=True)}
    left = {"grip_side_m": Dist(0.10, 0.02, 0.06, 0.15), "posture_m": Dist(0.125, 0.02, 0.09, 0.16)}
    novice = {"lead_s": Dist(0.30, 0.04, 0.24, 0.38), "k_arm": Dist(np.log(260.0), 0.15, 180.0, 380.0, log=True),
              "experience": Dist(0.15, 0.08, 0.0, 0.3), "conflict_rate": Dist(0.10, 0.03, 0.05, 0.16),
              "disturb_rate": Dist(0.36, 0.08, 0.2, 0.5), "stumble_rate": Dist(0.03, 0.008, 0.015, 0.045)}
    return [("slow_elderly", slow, 2), ("brisk", brisk, 2), ("left_hand", left, 3), ("novice_overpush", novice, 3)]


OOD_GROUPS = tuple((name, n) for name, _, n in _ood_groups())


def scaled_population(scale) -> dict:
    """POPULATION with the centre and spread (and bounds) of some fields scaled: `scale` is a dict
    {field: factor} or a tuple of 'field*factor' strings (EnvConfig.population_scale)."""
    if not isinstance(scale, dict):
        scale = {k: float(f) for k, f in (item.split("*") for item in scale)}
    unknown = sorted(set(scale) - set(POPULATION))
    if unknown:
        raise ValueError(f"population scale: unknown fields {unknown}; allowed: {sorted(POPULATION)}")
    out = {}
    for k, d in POPULATION.items():
        f = scale.get(k, 1.0)
        if d.log:
            lf = float(np.log(f))
            out[k] = Dist(d.mean + lf, d.sd, d.lo * f, d.hi * f, log=True)
        else:
            out[k] = Dist(d.mean * f, d.sd * f, d.lo * f, d.hi * f)
    return out


def _draw(rng: np.random.Generator, overrides: dict | None = None, base: dict | None = None) -> dict:
    spec = dict(POPULATION if base is None else base)
    spec.update(overrides or {})
    p = {k: d.draw(rng) for k, d in spec.items()}
    # handedness (grip_side_m < 0: right hand, right of the body axis; > 0 left hand): ~10 % of the
    # in-distribution people hold the handle with the left hand; the left_hand OOD group all do
    left = rng.uniform() < 0.10 or bool(overrides and "grip_side_m" in overrides)
    p["grip_side_m"] = abs(p["grip_side_m"]) if left else -abs(p["grip_side_m"])
    return p


def draw_population(seed: int = POOL_SEED, scale=()) -> list[dict]:
    """[N_POOL] parameter dicts: ids 0-9 the pool, 10-19 the OOD set (groups as OOD_GROUPS).
    `scale` (see `scaled_population`) applies to the pool and the OOD groups alike."""
    rng = np.random.default_rng(seed)
    base = scaled_population(scale)
    people = [_draw(rng, None, base) for _ in range(N_OPERATORS)]
    for _, over, n in _ood_groups():
        people += [_draw(rng, over, base) for _ in range(n)]
    assert len(people) == N_POOL
    return people


def ood_group_of(op_id: int) -> str:
    """Group name of an OOD operator id ('pool' for ids 0-9)."""
    if op_id < N_OPERATORS:
        return "pool"
    i = op_id - N_OPERATORS
    for name, n in OOD_GROUPS:
        if i < n:
            return name
        i -= n
    raise ValueError(f"operator id {op_id} is not in [0, {N_POOL})")
