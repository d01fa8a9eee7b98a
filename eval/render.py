"""An MP4 video of one closed-loop trial: the Go2 on its course, the handle force and the authority.

    python -m eval.render --out FILE.mp4 [--method Ours] [--scenario forward] [--seed 0]
                          [--trial 0] [--operators heldout|ood] [--seconds S] [--fps 25]
                          [--width 640] [--height 480]

The trial is the evaluation's own (`eval/evaluate.py`: the same seed and trial index give the same
operator, course, slick patches and obstacles), simulated in JAX/MJX with every 50 Hz record carrying
the full qpos, then drawn offscreen with MuJoCo's renderer: EGL by default (`MUJOCO_GL=egl`, a GPU
machine or Mesa's software EGL), `MUJOCO_GL=osmesa` where only OSMesa exists; the backend is checked before
anything is simulated, and a missing library is named with the package to install. Drawn over the scene:

* the handle force on the robot as an arrow from the grip, 2 cm per newton, orange, red above
  f_crit (38 N, eq. 28);
* the effective human authority alpha~ (eq. 26) as a bar over the robot: its filled part is alpha~
  (0: robot authority, 1: human authority), green-blue, red while the critical set holds;
* the person as a grey column at the tracked waist position.

Encoding needs `imageio-ffmpeg` (installed with the `dev` and `video` extras); the camera follows
the robot. Writes FILE (an .mp4) and FILE's trace beside it (`.json`: t, alpha_eff, |f|, critical).
"""

from __future__ import annotations

import os
import sys

FORCE_M_PER_N = 0.02  # arrow length per newton of handle force
BAR_LEN_M = 0.6  # authority bar length (alpha~ = 1)
F_CRIT_N = 38.0  # eq. (28)


GL_HELP = {
    "egl": "EGL: a GPU driver, or Mesa's software EGL on a CPU machine (Debian/Ubuntu: "
           "apt-get install libegl1 libgl1-mesa-dri)",
    "osmesa": "OSMesa, software rendering (Debian/Ubuntu: apt-get install libosmesa6)",
    "glfw": "GLFW: needs a display (an X server, or Xvfb: apt-get install xvfb; xvfb-run python -m eval.render ...)",
}
TRUNK_RGBA = (0.85, 0.87, 0.9, 1.0)  # the Go2's light-grey shell
GROUND_RGB = ((0.62, 0.58, 0.46), (0.50, 0.47, 0.37))  # the checker of the ground (relief reads in its squares)


def _gl_setup():
    """MUJOCO_GL defaults to egl (set before mujoco is first imported to take effect)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def check_gl() -> str:
    """Makes and frees a 16x16 offscreen OpenGL context with MUJOCO_GL's backend before anything is
    simulated; returns the backend. Raises RuntimeError naming the backend, what failed and which system
    package or MUJOCO_GL value to use instead."""
    _gl_setup()
    backend = os.environ["MUJOCO_GL"].lower()
    try:
        import mujoco

        ctx = mujoco.GLContext(16, 16)
        ctx.make_current()
        ctx.free()
    except Exception as e:  # noqa: BLE001 - any failure of the GL platform (import, library, context)
        others = "; ".join(f"MUJOCO_GL={k}: {v}" for k, v in GL_HELP.items() if k != backend)
        raise RuntimeError(f"eval.render cannot make an OpenGL context with MUJOCO_GL={backend} "
                           f"({type(e).__name__}: {e}). It needs {GL_HELP.get(backend, 'that backend installed')}. "
                           f"Or choose another backend: {others}.") from e
    return backend


def _add_connector(scn, kind, width, a, b, rgba):
    import mujoco
    import numpy as np

    if scn.ngeom >= scn.maxgeom:
        return
    g = scn.geoms[scn.ngeom]
    mujoco.mjv_initGeom(g, kind, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1), np.asarray(rgba, np.float32))
    mujoco.mjv_connector(g, kind, width, np.asarray(a, np.float64), np.asarray(b, np.float64))
    scn.ngeom += 1


def frames(mj_model, qpos, wrench, alpha_eff, critical, waist, grip_body, width=640, height=480, every=2):
    """Yields [height, width, 3] uint8 frames of the records (every `every`-th of the 50 Hz series).

    qpos [T, nq], wrench [T, 6] (world, on the robot at the grip), alpha_eff [T], critical [T] bool,
    waist [T, 2] (the person's tracked waist, world xy); grip_body [3]: the grip in the base frame."""
    import mujoco
    import numpy as np

    T = len(qpos)
    for name, a, shape in (("wrench", wrench, (T, 6)), ("alpha_eff", alpha_eff, (T,)), ("critical", critical, (T,)),
                           ("waist", waist, (T, 2))):
        if np.shape(a) != shape:
            raise ValueError(f"{name} has shape {np.shape(a)}, expected {shape} (qpos has {T} samples)")
    if np.shape(qpos)[1:] != (mj_model.nq,):
        raise ValueError(f"qpos has shape {np.shape(qpos)}, expected [T, {mj_model.nq}]")
    d = mujoco.MjData(mj_model)
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = 2.6, -22.0, 135.0
    r = mujoco.Renderer(mj_model, height, width)
    try:
        for t in range(0, T, every):
            d.qpos[:] = qpos[t]
            mujoco.mj_forward(mj_model, d)
            base = d.qpos[:3].copy()
            cam.lookat[:] = base
            r.update_scene(d, cam)
            scn = r.scene
            R = d.xmat[1].reshape(3, 3)  # body 1: the trunk (go2_model: world, base, ...)
            grip = d.xpos[1] + R @ np.asarray(grip_body)
            f = np.asarray(wrench[t][:3], np.float64)
            fn = float(np.linalg.norm(f))
            if fn > 0.5:
                _add_connector(scn, mujoco.mjtGeom.mjGEOM_ARROW, 0.015, grip, grip + FORCE_M_PER_N * f,
                               (1.0, 0.1, 0.1, 1.0) if fn > F_CRIT_N else (1.0, 0.55, 0.0, 1.0))
            a0 = base + np.array([0.0, -BAR_LEN_M / 2, 0.45])
            a1 = a0 + np.array([0.0, BAR_LEN_M, 0.0])
            _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.012, a0, a1, (0.3, 0.3, 0.3, 0.35))
            al = float(np.clip(alpha_eff[t], 0.0, 1.0))
            if al > 1e-3:
                col = (0.9, 0.1, 0.1, 1.0) if bool(critical[t]) else (0.1, 0.4 + 0.5 * al, 1.0 - 0.6 * al, 1.0)
                _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.025, a0, a0 + al * (a1 - a0), col)
            w = np.asarray(waist[t], np.float64)
            _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.12, [w[0], w[1], 0.12], [w[0], w[1], 1.55],
                           (0.6, 0.6, 0.65, 0.6))
            yield r.render().copy()
    finally:
        r.close()


def write_mp4(path: str, frame_iter, fps: int) -> int:
    """Encodes frames (uint8 [H, W, 3]) as H.264 MP4 at `fps`; returns the number written. Writes to a
    temporary file first and renames it (never a half-written video under the final name)."""
    try:
        import imageio_ffmpeg
    except ImportError as e:
        raise RuntimeError("eval.render needs imageio-ffmpeg to encode MP4: pip install imageio-ffmpeg "
                           "(or pip install -e '.[video]')") from e
    tmp = path + ".part.mp4"
    n, writer = 0, None
    try:
        for fr in frame_iter:
            if writer is None:
                h, w = fr.shape[:2]
                writer = imageio_ffmpeg.write_frames(tmp, (w, h), fps=fps, macro_block_size=1,
                                                     output_params=["-pix_fmt", "yuv420p"], ffmpeg_log_level="error")
                writer.send(None)
            writer.send(fr)
            n += 1
    finally:
        if writer is not None:
            writer.close()
    if n == 0:
        raise ValueError("no frames to write")
    os.replace(tmp, path)
    return n


def course_mj_model(env, m_b, axes, i: int = 0):
    """A MuJoCo C copy of the scene with trial i's heightfield (terrain + friction map) and obstacles, lit
    for a video (`render_spec`: a checker on the ground so that its relief reads, a key light casting shadows
    from the side and a fill light, the trunk in the Go2's light grey); kinematics as the env's model."""
    import mujoco
    import numpy as np

    m = render_spec(env).compile()
    ref = env.mj_model
    got, want = (m.nq, m.ngeom, m.nbody, m.nhfielddata), (ref.nq, ref.ngeom, ref.nbody, ref.nhfielddata)
    if got != want:
        raise RuntimeError(f"the render scene's (nq, ngeom, nbody, nhfielddata) {got} differ from the env "
                           f"model's {want}")
    m.hfield_data[:] = ref.hfield_data
    m.geom_pos[:] = ref.geom_pos
    for field in ("hfield_data", "geom_pos"):
        if getattr(axes, field) is not None:
            getattr(m, field)[:] = np.asarray(getattr(m_b, field)[i]).reshape(getattr(m, field).shape)
    m.vis.headlight.ambient[:] = 0.25
    m.vis.headlight.diffuse[:] = 0.35
    m.vis.headlight.specular[:] = 0.05
    trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    if trunk >= 0:
        m.geom_rgba[(m.geom_bodyid == trunk) & (m.geom_group < 3)] = TRUNK_RGBA
    return m


def render_spec(env):
    """The env's scene MJCF (`scene.scene_xml`) with visual additions only: a checker texture and material
    on the terrain, a shadow-casting key light and a fill light (no geom, body or joint added)."""
    import mujoco

    from uasc_jax.envs import scene
    from uasc_jax.envs.go2_model import GO2_XML_PATH

    spec = mujoco.MjSpec.from_string(scene.scene_xml(env.cfg.terrain, float(env.mj_model.opt.timestep)),
                                     include={"go2.xml": GO2_XML_PATH.read_bytes()})
    spec.add_texture(name="ground", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     width=512, height=512, rgb1=list(GROUND_RGB[0]), rgb2=list(GROUND_RGB[1]))
    mat = spec.add_material(name="ground", texrepeat=[40, 40], specular=0.1)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "ground"
    for g in spec.geoms:
        if g.name == "terrain":
            g.material = "ground"
            g.rgba = [1.0, 1.0, 1.0, 1.0]
    spec.worldbody.add_light(pos=[3.0, -3.0, 5.0], dir=[-0.5, 0.5, -0.7], diffuse=[0.75, 0.72, 0.65],
                             specular=[0.2, 0.2, 0.2], castshadow=True)
    spec.worldbody.add_light(pos=[-3.0, 3.0, 4.0], dir=[0.5, -0.5, -0.7], diffuse=[0.3, 0.32, 0.38], castshadow=False)
    return spec


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.render", __doc__)
    ap.add_argument("--out", required=True, help="the MP4 file to write")
    ap.add_argument("--method", default="Ours", help="a Table II method or Table III variant (default Ours)")
    ap.add_argument("--scenario", default="forward", help="forward, backward, rightward, leftward or S-bend")
    ap.add_argument("--seed", type=int, default=0, help="the evaluation's trial seed (default 0)")
    ap.add_argument("--trial", type=int, default=0, help="trial index within the scenario (default 0)")
    ap.add_argument("--operators", default="heldout", choices=("heldout", "ood"), help="operator set (default heldout)")
    ap.add_argument("--seconds", type=float, default=None, help="length (default: the scenario's time limit)")
    ap.add_argument("--fps", type=int, default=25, help="frames per second, a divisor of 50 (default 25)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args(argv)
    if args.fps <= 0 or 50 % args.fps:
        ap.error(f"--fps must divide 50 (the record rate), got {args.fps}")
    if args.width < 16 or args.height < 16 or args.trial < 0:
        ap.error("--width/--height must be >= 16 and --trial >= 0")
    if not args.out.endswith(".mp4"):
        ap.error(f"--out must name an .mp4 file, got {args.out!r}")
    try:
        check_gl()  # before minutes of simulation: a machine without the GL library learns it now
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    import jax
    import numpy as np

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, write_json
    from uasc_jax.config import ConfigError
    from uasc_jax.control import shared as sh
    from uasc_jax.envs.go2_model import HANDLE_GRIP
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default

    try:
        (scenario,) = sc.check_scenarios([args.scenario])
        variant, _, _ = sh.configuration(args.method)
        ops = protocol.operator_set(args.operators)
        if args.seed in protocol.TUNING_SEEDS:
            raise ConfigError(f"seed={args.seed} is the baselines' tuning seed")
    except ConfigError as e:
        ap.error(str(e))
    limit = sc.SCENARIOS[scenario].time_limit_s
    seconds = limit if args.seconds is None else args.seconds
    if not 0 < seconds <= limit:
        ap.error(f"--seconds must be in (0, {limit}] (the {scenario} time limit), got {seconds}")
    cache.enable_compilation_cache()
    ts = sc.trial_set([scenario], args.trial + 1, ops, args.seed).take(np.asarray([args.trial]))
    env = sc.course_env(seconds, record_qpos=True)
    m_b, axes = sc.course_model(env, ts)
    print(f"simulating {args.method} on {scenario} (seed {args.seed}, trial {args.trial}, {seconds:g} s; "
          "the first run compiles for a few minutes on a CPU)...", file=sys.stderr, flush=True)
    run = sc.make_trial_rollout(env, sh.SharedController(env, variant), axes, env.cfg.n_map_ticks)
    _, _, (rec, crec) = run(sh.shared_params(args.method, load_default(variant)), m_b, *sc.trial_inputs(ts))
    rec, crec = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], (rec, crec))
    m = course_mj_model(env, m_b, axes)
    every = 50 // args.fps
    n_frames = (len(rec.qpos) + every - 1) // every
    bar = Progress(n_frames, "render", unit="frame")

    def counted(it):
        for k, fr in enumerate(it):
            bar.update(k + 1)
            yield fr

    n = write_mp4(args.out, counted(frames(m, rec.qpos, rec.wrench, crec["alpha_eff"], crec["critical"], rec.waist,
                                           HANDLE_GRIP, args.width, args.height, every)), args.fps)
    bar.close()
    fn = np.linalg.norm(rec.wrench[:, :3], axis=-1)
    t = np.arange(len(fn)) / env.cfg.rates.control_hz
    write_json(os.path.splitext(args.out)[0] + ".json", {
        "meta": meta(argv, seed=args.seed), "method": args.method, "scenario": scenario, "trial": args.trial,
        "frames": n, "fps": args.fps, "units": {"t": "s", "f_norm": "N", "alpha_eff": "1"},
        "t": t.tolist(), "alpha_eff": crec["alpha_eff"].tolist(), "f_norm": fn.tolist(),
        "critical": np.asarray(crec["critical"], bool).tolist(), "fallen": bool(rec.fallen[-1])})
    print(f"wrote {args.out} ({n} frames at {args.fps} fps, {args.width}x{args.height})")
    return 0


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
