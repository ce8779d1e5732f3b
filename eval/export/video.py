"""Render one world of a policy's rollout to mp4 with MuJoCo's renderer.

    python -m eval.export.video --policy policies/n2_flat --out rollout.mp4 [--seconds 10]
        [--width 640 --height 480] [--fps 25] [--command VX VY WZ] [--set PATH=VALUE ...]

The scene is the team's MJCF (``newtoncarry.sim.export_mjcf``, the model ``SolverMuJoCo``
compiles) plus the terrain's height field, drawn by ``mujoco.Renderer`` at the simulated
poses: every body's pose from the Newton state is written into ``mjData`` (body and geom
frames, what the renderer draws), so the picture is exactly the simulation's and the arms'
hinge constraints need not be solved again. The camera follows the payload. The frame rate
divides the 50 Hz control rate, so the video plays in real time.

Rendering is headless: ``MUJOCO_GL=egl`` (Mesa's software EGL works on a CPU machine:
``apt-get install libegl1 libgl1-mesa-dri``) unless ``MUJOCO_GL`` is set, or ``osmesa``
where only OSMesa is installed (``libosmesa6``). The environment is the policy's own, with
episodes starting at t = 0.
"""

from __future__ import annotations

import argparse
import ctypes.util
import os
import sys
import tempfile
import warnings

# MuJoCo picks its OpenGL backend once, when it is first imported (the simulation imports it).
if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "osmesa" if not ctypes.util.find_library("EGL") and ctypes.util.find_library(
        "OSMesa") else "egl"

import numpy as np  # noqa: E402

from eval.cli import parse, wrote  # noqa: E402
from eval.export.scene import ARMS_NOTE  # noqa: E402
from eval.export.replay import add_rollout_arguments, body_labels, open_rollout, replay  # noqa: E402


ROBOT_RGBA = [0.85, 0.55, 0.25, 1.0]
PAYLOAD_RGBA = [0.3, 0.45, 0.7, 1.0]


def team_spec(env):
    """``mujoco.MjSpec`` of ``env``'s team on its terrain, with lights, colors and a checkered floor."""
    import mujoco

    from newtoncarry.sim.export_mjcf import export_team_mjcf

    model_cfg = env.cfg.model
    with tempfile.TemporaryDirectory() as tmp:
        path = export_team_mjcf(os.path.join(tmp, "team.xml"), model_cfg.robot, model_cfg.team, model_cfg.sim,
                                device=str(env.sim.device))
        spec = mujoco.MjSpec.from_file(path)
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.65, 0.78, 0.9], rgb2=[0.15, 0.2, 0.3], width=256, height=256)
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.5, 0.54, 0.58], rgb2=[0.38, 0.42, 0.46], width=256, height=256)
    spec.add_material(name="floor", texrepeat=[1, 1], reflectance=0.05).textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.worldbody.add_light(pos=[0, 0, 6], dir=[0.3, 0.2, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             diffuse=[0.6, 0.6, 0.6], castshadow=False)
    spec.visual.headlight.ambient, spec.visual.headlight.diffuse = [0.35] * 3, [0.45] * 3
    for body in spec.bodies:
        if body.name == "world":
            continue
        color = PAYLOAD_RGBA if body.name == "payload" else ROBOT_RGBA
        for geom in body.geoms:
            geom.rgba = color
    grid = env.sim.terrain
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_PLANE:
            if grid.is_flat:
                # size 0: an infinite plane, 0.5 m checks; white, so that the texture's colors show
                geom.material, geom.size, geom.rgba = "floor", [0, 0, 0.5], [1, 1, 1, 1]
            else:
                spec.delete(geom)  # the simulation has the height field instead
    if not grid.is_flat:
        _add_height_field(spec, grid)
    return spec


def _add_height_field(spec, grid) -> None:
    """The terrain as a MuJoCo height field laid as ``TeamSim`` lays Newton's (rows along y)."""
    import mujoco

    ny, nx = grid.heights.shape
    lo, hi = float(grid.heights.min()), float(grid.heights.max())
    span = max(hi - lo, 1e-3)
    hx, hy = (nx - 1) * grid.spacing / 2, (ny - 1) * grid.spacing / 2
    spec.add_hfield(name="terrain", size=[hx, hy, span, 0.1], nrow=ny, ncol=nx,
                    userdata=((grid.heights - lo) / span).astype(np.float32).ravel().tolist())
    # a height field's texture spans the whole field: repeat it for 1 m checks
    spec.add_material(name="terrain", texrepeat=[2 * hx, 2 * hy]).textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain", material="terrain",
                            pos=[grid.origin[0] + hx, grid.origin[1] + hy, lo], contype=0, conaffinity=0)


class HeadlessGLError(RuntimeError):
    """No OpenGL context: neither EGL nor OSMesa works here."""


class TeamRenderer:
    """Draws ``env``'s team at given body poses (``eval.export.replay.body_poses``) with a camera that
    follows the payload."""

    def __init__(self, env, width: int = 640, height: int = 480):
        import mujoco

        spec = team_spec(env)
        spec.visual.global_.offwidth, spec.visual.global_.offheight = max(width, 640), max(height, 480)
        self.model = model = spec.compile()
        self.data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, self.data, model.key("stand").id)
        mujoco.mj_kinematics(model, self.data)  # static geoms (floor, terrain) stay where this puts them
        # Newton's bodies are the MJCF's bodies with "/" written "_", in the same frames (tested)
        self.body_ids = np.array([model.body(label.replace("/", "_")).id for label in body_labels(env)])
        self.payload = body_labels(env).index("payload")
        slot = {b: i for i, b in enumerate(self.body_ids)}
        self.geom_ids = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in slot])
        self.geom_slot = np.array([slot[model.geom_bodyid[g]] for g in self.geom_ids])
        self.geom_local_mat = np.stack([_quat_mat(model.geom_quat[g]) for g in self.geom_ids])
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = 2.5 + 0.5 * env.num_robots
        self.camera.azimuth, self.camera.elevation = 135.0, -25.0
        try:
            self.renderer = mujoco.Renderer(model, height, width)
        except Exception as e:  # the error's type depends on the backend (ImportError, GLError, ...)
            raise HeadlessGLError(f"headless rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')} failed ({e}); "
                                  "install libegl1 libgl1-mesa-dri, or libosmesa6 and set MUJOCO_GL=osmesa") from None

    def set_poses(self, poses: np.ndarray) -> None:
        """Write body poses ``[bodies, 7]`` (xyz, quaternion xyzw) into ``data``'s body and geom frames."""
        d = self.data
        pos, quat = poses[:, :3], poses[:, [6, 3, 4, 5]]  # MuJoCo quaternions are w first
        rot = np.stack([_quat_mat(q) for q in quat])
        d.xpos[self.body_ids], d.xquat[self.body_ids] = pos, quat
        d.xmat[self.body_ids] = rot.reshape(-1, 9)
        local = self.model.geom_pos[self.geom_ids]
        body_rot = rot[self.geom_slot]
        d.geom_xpos[self.geom_ids] = pos[self.geom_slot] + np.einsum("gij,gj->gi", body_rot, local)
        d.geom_xmat[self.geom_ids] = (body_rot @ self.geom_local_mat).reshape(-1, 9)

    def render(self, poses: np.ndarray) -> np.ndarray:
        """``[height, width, 3]`` uint8 image of the team at ``poses``."""
        self.set_poses(poses)
        self.camera.lookat[:] = poses[self.payload, :3]
        self.renderer.update_scene(self.data, self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def _quat_mat(quat_wxyz) -> np.ndarray:
    import mujoco

    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=np.float64))
    return mat.reshape(3, 3)


def frame_stride(env, fps: float) -> int:
    """Control steps per video frame (at least 1)."""
    return max(1, int(round(1.0 / (fps * env.dt))))


def render_rollout(policy, env, steps: int, view: TeamRenderer, on_frame, stride: int = 2, command=None,
                   seed: int = 0, progress: bool = True) -> int:
    """Run the rollout and call ``on_frame(image)`` every ``stride`` control steps (first at
    step 0); returns the number of frames."""
    frames = 0

    def on_step(t, info, poses):
        nonlocal frames
        if t % stride == 0:
            on_frame(view.render(poses))
            frames += 1

    replay(policy, env, steps, on_step, command, seed, desc="video", progress=progress)
    return frames


class Mp4Writer:
    """H.264 mp4 through imageio-ffmpeg (its own ffmpeg binary): ``send(image)`` per frame."""

    def __init__(self, path: str, width: int, height: int, fps: float, comment: str = ARMS_NOTE):
        import imageio_ffmpeg

        # macro_block_size 2: any even size is kept as it is (yuv420p needs even sizes)
        self._frames = imageio_ffmpeg.write_frames(path, (width, height), fps=fps, codec="libx264",
                                                   macro_block_size=2, quality=7,
                                                   output_params=["-metadata", f"comment={comment}"])
        with warnings.catch_warnings():
            # JAX warns about any fork; ffmpeg is exec'd right after it, so JAX's threads don't matter
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            self._frames.send(None)  # starts ffmpeg

    def send(self, image: np.ndarray) -> None:
        self._frames.send(np.ascontiguousarray(image))

    def close(self) -> None:
        self._frames.close()


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_rollout_arguments(p, seconds=10.0, out="rollout.mp4", out_help="mp4 file to write")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=25.0, help="video frame rate (rounded to divide the 50 Hz control)")
    args = parse(p, "eval.export.video", argv)
    if args.width < 2 or args.height < 2 or args.width % 2 or args.height % 2:
        raise SystemExit(f"eval.export.video: --width and --height must be even (H.264), got {args.width}x{args.height}")
    if args.fps <= 0:
        raise SystemExit(f"eval.export.video: --fps must be positive, got {args.fps}")
    policy, env, steps = open_rollout(args)
    stride = frame_stride(env, args.fps)
    try:
        view = TeamRenderer(env, args.width, args.height)
    except HeadlessGLError as e:
        raise SystemExit(f"eval.export.video: {e}") from None
    writer = Mp4Writer(args.out, args.width, args.height, fps=1.0 / (stride * env.dt))
    try:
        frames = render_rollout(policy, env, steps, view, writer.send, stride, args.command, args.seed)
    finally:
        writer.close()
        view.close()
    print(ARMS_NOTE, file=sys.stderr)
    wrote(f"{args.out} ({frames} frames at {1.0 / (stride * env.dt):g} fps)")
    return args.out


if __name__ == "__main__":
    main()
