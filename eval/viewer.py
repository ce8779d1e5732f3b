"""A live browser viewer of one world of a policy's rollout, steered with command sliders (viser).

:class:`LiveTeam` steps the policy's environment with the command a caller sets (``command``),
a push of the payload (:meth:`LiveTeam.push`) and a reset on request; :class:`TeamScene` draws
the team in a ``viser`` scene: a frame per body with one node per primitive of
``eval.export.scene.primitives`` under it, the terrain, and the payload's commanded (green)
and actual (blue) velocity as arrows; :func:`start` puts both behind a page with sliders for
``vx``, ``vy``, ``wz`` (:class:`Controls`), buttons to push and reset, and a readout of the
tracking error and the step rate; :class:`Loop` runs the simulation in real time (or as fast as
it goes, and says so). ``scenarios.play --viewer`` is its command line.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time

import numpy as np

from eval.export.scene import ARMS_NOTE, ARROW_COLORS, primitives, terrain_mesh, velocity_arrows, world_poses

#: the viewer's episodes last an hour; the env's own push comes in its last second (the page's button
#: pushes at any time: it lends that step the push time, which must lie inside the episode)
LIVE_OVERRIDES = {"episode_length": "3600", "randomization.push_time": "3599"}


def live_env(policy, device=None, overrides=None, robots=None):
    """The policy's environment with one world, evaluation settings and :data:`LIVE_OVERRIDES`."""
    from eval.export.replay import replay_env

    return replay_env(policy, device, LIVE_OVERRIDES | dict(overrides or {}), robots=robots)


class LiveTeam:
    """One world of ``env`` driven by ``policy`` step by step, with the command in ``command``."""

    def __init__(self, policy, env, seed: int = 0):
        import jax

        self.policy, self.env = policy, env
        self._key = jax.random.PRNGKey(seed)
        self._reset, self._step = jax.jit(env.reset), jax.jit(env.step)
        self._set_command = jax.jit(env.with_command)
        self._act = policy.actor(deterministic=True)
        self.command = np.zeros(3)
        self.push_speed = float(env.cfg.randomization.push_speed_range[1]) or 1.0
        self._rng = np.random.default_rng(seed)
        self._push, self._want_reset = None, False
        self.seen_obs = None  # the observations the policy last acted on
        self.reset()

    def reset(self) -> None:
        """Start a new episode now (:meth:`request_reset` from another thread: at the next step)."""
        import jax

        self._key, key = jax.random.split(self._key)
        self.state, self.obs = self._reset(key)
        self.policy.check_observations(self.obs)
        self._want_reset = False

    def request_reset(self) -> None:
        """Reset at the next :meth:`step` (the page's button, from viser's thread)."""
        self._want_reset = True

    def push(self, velocity=None) -> None:
        """Kick the payload at the next step: ``velocity`` [m/s] (world frame), by default
        ``push_speed`` in a random horizontal direction."""
        if velocity is None:
            angle = self._rng.uniform(0, 2 * np.pi)
            velocity = self.push_speed * np.array([np.cos(angle), np.sin(angle), 0.0])
        self._push = np.asarray(velocity, np.float32)

    def step(self) -> dict:
        """One control step; world 0's info as numpy (command, payload velocities, tracking)."""
        import jax
        import jax.numpy as jnp

        if self._want_reset:
            self.reset()
        state, obs = self._set_command(self.state, self.obs, np.asarray(self.command, np.float32))
        pushed, self._push = self._push, None
        if pushed is not None:  # the env applies its push at push_step: stand there for one step
            t = state.t
            state = state._replace(t=jnp.full_like(t, self.env.push_step),
                                   push_velocity=jnp.broadcast_to(pushed, state.push_velocity.shape))
        self.seen_obs = obs
        state, self.obs, _, _, _, info = self._step(state, self._act(obs))
        if pushed is not None:
            state = state._replace(t=jnp.where(state.t == 0, 0, t + 1))
        self.state = state
        keys = ("command", "payload_lin_vel", "payload_ang_vel", "tracking", "done")
        return {k: np.asarray(v)[0] for k, v in jax.device_get({k: info[k] for k in keys}).items()}

    def body_poses(self) -> np.ndarray:
        return self.env.sim.body_poses(0)


def tracking_error(info: dict) -> float:
    """[m/s] the payload's xy velocity against the commanded one (payload frame)."""
    return float(np.linalg.norm(info["payload_lin_vel"][:2] - info["command"][:2]))


def _wxyz(pose: np.ndarray) -> np.ndarray:
    return np.asarray(pose)[..., [6, 3, 4, 5]]


class TeamScene:
    """The team in ``server``'s scene: one frame per body, one node per primitive under it."""

    def __init__(self, server, env):
        self.server, self.env = server, env
        self.labels = env.sim.body_labels()
        self.prims = primitives(env)
        self.frames = [server.scene.add_frame(f"/team/b{i}", show_axes=False) for i in range(len(self.labels))]
        self.nodes = [self._add(f"/team/b{p.body}/p{k}", p) for k, p in enumerate(self.prims)]
        vertices, triangles = terrain_mesh(env.sim.terrain)
        self.terrain = server.scene.add_mesh_simple("/terrain", vertices.astype(np.float32), triangles.astype(np.uint32),
                                                    color=_rgb(0.55, 0.6, 0.55), flat_shading=True)
        server.scene.add_grid("/grid", width=40.0, height=40.0, cell_size=0.5, section_size=2.0,
                              position=(0.0, 0.0, 0.002))
        self.arrows = server.scene.add_arrows("/velocity", np.zeros((2, 2, 3), np.float32),
                                              (np.array(ARROW_COLORS) * 255).astype(np.uint8),
                                              shaft_radius=0.015, head_radius=0.04, head_length=0.08)
        self.payload = self.labels.index("payload")

    def _add(self, name: str, p):
        scene, color, wxyz = self.server.scene, _rgb(*p.color), _wxyz(p.pose)
        pose = dict(position=p.pose[:3], wxyz=wxyz)
        if p.kind == "box":
            return scene.add_box(name, color=color, dimensions=tuple(2 * s for s in p.size), **pose)
        if p.kind == "sphere":
            return scene.add_icosphere(name, radius=p.size[0], color=color, subdivisions=2, **pose)
        if p.kind == "cylinder":
            return scene.add_cylinder(name, radius=p.size[0], height=2 * p.size[1], color=color, **pose)
        vertices, faces = capsule_mesh(*p.size)
        return scene.add_mesh_simple(name, vertices, faces, color=color, **pose)

    def update(self, body_poses: np.ndarray, info: dict | None = None) -> None:
        """Move the bodies to ``body_poses`` and the arrows to ``info``'s velocities."""
        with self.server.atomic():
            for frame, pose in zip(self.frames, body_poses):
                frame.position, frame.wxyz = pose[:3], _wxyz(pose)
            if info is not None:
                self.arrows.points = velocity_arrows(body_poses[self.payload], info)

    def node_world_poses(self) -> np.ndarray:
        """``[primitives, 7]`` world poses of the nodes as the scene holds them (frame then node)."""
        from eval.export.scene import compose

        def pose(h):
            w = np.asarray(h.wxyz, np.float64)
            return np.r_[np.asarray(h.position, np.float64), w[1:], w[:1]]

        return np.stack([compose(pose(self.frames[p.body]), pose(n)) for p, n in zip(self.prims, self.nodes)])

    def primitive_world_poses(self, body_poses: np.ndarray) -> np.ndarray:
        return world_poses(self.prims, body_poses)


def capsule_mesh(radius: float, half_height: float):
    """Vertices and faces of a capsule along z (trimesh, a viser dependency)."""
    import trimesh

    mesh = trimesh.creation.capsule(height=2 * half_height, radius=radius, count=[12, 12])
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32)


def _rgb(r, g, b) -> tuple[int, int, int]:
    return int(255 * r), int(255 * g), int(255 * b)


class Controls:
    """The page's sliders, buttons and readout, bound to a :class:`LiveTeam`."""

    def __init__(self, server, live: LiveTeam):
        cmd = live.env.cfg.commands
        gui = server.gui
        gui.add_markdown(ARMS_NOTE)
        self.sliders = [gui.add_slider(label, -hi, hi, 0.05, float(v)) for label, hi, v in zip(
            ("vx [m/s]", "vy [m/s]", "wz [rad/s]"), (cmd.max_lin_vel_x, cmd.max_lin_vel_y, cmd.max_ang_vel_z),
            live.command)]
        gui.add_button("push payload").on_click(lambda _: live.push())
        gui.add_button("reset").on_click(lambda _: live.request_reset())
        self.readout = gui.add_markdown("starting...")
        self.live = live

    def read_command(self) -> None:
        self.live.command = np.array([s.value for s in self.sliders], np.float64)

    def show(self, error_m_s: float, steps_per_s: float) -> None:
        real_time = steps_per_s * self.live.env.dt
        self.readout.content = (f"**tracking error** {error_m_s:.2f} m/s  \n**step rate** {steps_per_s:.0f} steps/s "
                                f"({real_time:.2f}x real time)")


class Loop:
    """Steps ``live`` at the control rate (or as fast as it can) and shows it in ``scene``."""

    def __init__(self, live: LiveTeam, scene: TeamScene, controls: Controls):
        self.live, self.scene, self.controls = live, scene, controls
        self.stop = threading.Event()
        self.steps, self.wall_s = 0, 0.0  # steps run; the wall time of all but the first (compiles), waits left out
        self.steps_per_s, self.error = 0.0, 0.0

    def mean_steps_per_s(self) -> float:
        return (self.steps - 1) / self.wall_s if self.wall_s > 0 else 0.0

    def run(self, max_steps: int | None = None) -> None:
        """Step until ``stop`` is set (or ``max_steps``), paced to the control rate."""
        dt, window = self.live.env.dt, []
        started = time.perf_counter()
        while not self.stop.is_set() and (max_steps is None or self.steps < max_steps):
            began = time.perf_counter()
            self.controls.read_command()
            info = self.live.step()
            self.scene.update(self.live.body_poses(), info)
            self.steps += 1
            now = time.perf_counter()
            if self.steps > 1:
                self.wall_s += now - began
            window = [t for t in window if now - t < 1.0] + [now]
            # achieved steps per second of wall time over the last second: at most the control rate
            self.steps_per_s = (len(window) - 1) / (window[-1] - window[0]) if len(window) > 1 else 0.0
            self.error = 0.9 * self.error + 0.1 * tracking_error(info)  # about 0.2 s of smoothing
            if self.steps % 10 == 1:  # five times a second, from the first step on
                self.controls.show(self.error, self.steps_per_s)
            wait = started + self.steps * dt - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                started -= wait  # behind: run flat out without catching up later


def start(policy, env, host: str = "127.0.0.1", port: int = 8080, seed: int = 0, verbose: bool = False):
    """The viser server, its scene, controls and simulation loop (not yet running)."""
    try:
        import viser
    except ImportError:
        raise ImportError('the viewer needs viser: pip install -e ".[viewer]"') from None

    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: the caller prints the URL
        server = viser.ViserServer(host=host, port=port, verbose=verbose)
    live = LiveTeam(policy, env, seed)
    scene = TeamScene(server, env)
    controls = Controls(server, live)
    scene.update(live.body_poses())
    aim_camera(server, live.body_poses()[scene.payload][:3], env.num_robots)
    return server, Loop(live, scene, controls)


def aim_camera(server, payload_xyz: np.ndarray, robots: int) -> None:
    """New pages look at the payload from behind its left, far enough back for ``robots`` robots."""
    server.initial_camera.look_at = tuple(payload_xyz)
    server.initial_camera.position = tuple(payload_xyz + (1.0 + 0.2 * robots) * np.array([-1.0, -1.6, 0.6]))
    server.initial_camera.up = (0.0, 0.0, 1.0)


def url(server) -> str:
    return f"http://{server.get_host()}:{server.get_port()}"


def stop(server) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
