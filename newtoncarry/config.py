"""Configuration of the team simulation: frozen dataclasses, one per concern.

Every number a user may want to change lives here, with a line saying what it is and
why it has its default. Scenarios are instances changed by dotted path
(``newtoncarry.overrides``); a run folder's ``scenario.json`` rebuilds its config
(``newtoncarry.scenario``).

Data flows one way through the package::

    config (this file) -> robot / team / terrain builders -> sim.TeamSim (Newton)
        -> bridge (zero-copy to JAX) -> env (observations, rewards) -> algos (policy)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

MIN_ROBOTS = 2
MAX_ROBOTS = 6
TERRAIN_TYPES = ("flat", "rough", "stairs_up", "stairs_down")
TERRAIN_COLUMNS = {
    "flat": ("flat",),
    "rough": ("rough",),
    "stairs": ("stairs_up", "stairs_down"),
    "mixed": ("flat", "rough", "stairs_up", "stairs_down"),
}
"""Tile type of each column of the terrain grid, per ``TerrainConfig.kind``."""
TERRAIN_CHOICES = tuple(TERRAIN_COLUMNS)
GRAPH_MODES = ("warp", "xla")
TERRAIN_COLLIDERS = ("mujoco", "cells")
TERRAIN_DISTANCES = ("along_command", "displacement")


@dataclass(frozen=True)
class RobotConfig:
    """One ANYmal C with a 4-DoF arm (geometry and masses: ``newtoncarry/sim/robot.py``)."""

    leg_kp: float = 80.0
    """Leg PD stiffness [N m/rad]; legged_gym's ANYmal C value."""
    leg_kd: float = 2.0
    """Leg PD damping [N m s/rad]; legged_gym's ANYmal C value."""
    leg_effort_limit: float = 80.0
    """Leg torque limit [N m] (ANYmal C drives)."""
    arm_kp: float = 300.0
    """Arm PD stiffness [N m/rad]. Stiff, so that the arm carries its share of the
    payload with millimetre-scale deflection in the holding pose."""
    arm_kd: float = 8.0
    """Arm PD damping [N m s/rad]."""
    arm_effort_limit: float = 80.0
    """Arm torque limit [N m]; the holding pose needs about 20 N m at the pitch joint."""
    armature: float = 0.01
    """Reflected rotor inertia added to every actuated joint [kg m^2]; keeps the
    small arm links well conditioned at dt = 5 ms."""
    joint_damping: float = 0.0
    """Passive joint damping [N m s/rad] (the public model uses 1; the PD kd already
    damps, so the default adds none)."""
    foot_friction: float = 0.8
    """Nominal friction of the feet (overridden per world by randomization)."""
    stand_hfe: float = 0.4
    """Default hip flexion [rad] (legged_gym ANYmal C: +0.4 front, -0.4 hind)."""
    stand_kfe: float = -0.8
    """Default knee flexion [rad] (legged_gym ANYmal C: -0.8 front, +0.8 hind)."""
    self_collisions: bool = True
    """Simulate collisions between non-adjacent links of one robot (arm against legs
    and base, leg against leg). The paper accounts for self-collisions."""


@dataclass(frozen=True)
class TeamConfig:
    """N robots hinged to one rectangular payload."""

    num_robots: int = 4
    """Team size N, 2..6."""
    payload_mass: float = 15.0
    """Nominal payload mass [kg] (paper: 15 kg, randomized by +-10 kg in training)."""
    payload_size: tuple[float, float, float] | None = None
    """Payload box extents (x, y, z) [m]. ``None`` derives it from the layout: the
    anchors' bounding box plus ``payload_margin`` on each side, 5 cm thick."""
    payload_margin: float = 0.3
    """Overhang of the payload beyond the outermost anchors [m] when derived."""
    row_spacing: float = 1.3
    """Distance between rows of robots along the payload x axis [m]; ANYmal C is about
    1.05 m long with its legs, which leaves 25 cm between rows."""
    lateral_spacing: float = 1.0
    """Distance between the two robots of a row along y [m]; ANYmal C is about 0.66 m
    wide at the feet, which leaves 34 cm."""
    hinge_axis: str = "y"
    """Axis of each arm-to-payload hinge in the robot's frame ('x' or 'y')."""


@dataclass(frozen=True)
class TerrainConfig:
    """Terrain grid in the style of Rudin et al.: rows are difficulty levels, columns
    are terrain types. One grid is shared by all worlds; each world stands on one tile."""

    kind: str = "flat"
    """'flat', 'rough', 'stairs' (up and down columns) or 'mixed' (all types)."""
    num_levels: int = 10
    """Rows of the grid (difficulty levels 0..num_levels-1)."""
    tile_size: float = 10.0
    """Edge of one square tile [m]; the 4.4 m spawn pad leaves 2.8 m (9 steps) of stairs on each side."""
    cell_size: float = 0.1
    """Rough terrain cell [m] (paper: 10 cm discretization)."""
    rough_max_height: float = 0.1
    """Half-range h of the rough cells at the hardest level: heights ~ U[-h, h] [m]."""
    stair_max_height: float = 0.07
    """Step height at the hardest level [m] (paper: 7 cm)."""
    stair_tread: float = 0.3
    """Step depth [m]."""
    samples_per_cell: int = 4
    """Heightfield samples per 10 cm cell: cells become flat tops with 2.5 cm ramps,
    which MuJoCo's heightfield collider handles without feet sinking."""
    flat_border: float = 1.0
    """Flat border around the whole grid [m]."""
    seed: int = 0
    """Seed of the terrain heights."""
    column_weights: tuple[float, ...] = ()
    """Share of the worlds on each column (``TERRAIN_COLUMNS[kind]``: flat, rough, stairs up,
    stairs down for 'mixed'), normalized; () puts equal shares on each (legged_gym's
    ``terrain_proportions``)."""


@dataclass(frozen=True)
class MujocoConfig:
    """Options of Newton's ``SolverMuJoCo`` (MuJoCo Warp) and of the hinges' constraint rows."""

    iterations: int = 20
    """Newton-solver iterations (a cap: a world stops when it converges). Fewer make a step
    cheaper and the teams fall more often (``docs/results/README.md``)."""
    ls_iterations: int = 10
    """Line-search iterations."""
    solver: str = "newton"
    integrator: str = "implicitfast"
    cone: str = "pyramidal"
    impratio: float = 10.0
    """Ratio of frictional to normal constraint impedance (MuJoCo ``impratio``). At MuJoCo's
    default of 1 the soft friction lets loaded feet creep and a standing team sinks; 10 holds it
    (``tests/test_model.py::test_default_impratio_stops_the_loaded_feet_from_creeping``)."""
    tolerance: float | None = None
    """Newton-solver convergence tolerance (None: SolverMuJoCo's 1e-6). A looser one barely
    shortens the solves: the method converges quadratically at the end (``docs/design.md``)."""
    ls_tolerance: float | None = None
    """Line-search tolerance (None: SolverMuJoCo's 0.01)."""
    warmstart: bool = False
    """Start each step's solver from the previous step's accelerations (MuJoCo's warm start;
    False sets ``mjDSBL_WARMSTART``). Off: on trained policies' states the solver then needs fewer
    iterations at the same hinge gaps and walking (``docs/design.md``, ``docs/results/README.md``)."""
    hinge_solref: tuple[float, float] = (0.01, 1.0)
    """MuJoCo ``solref`` (time constant [s], damping ratio) of the two CONNECT rows of every
    arm-to-payload hinge (``builder.set_hinge_solver_params``). The stiffness goes as
    1 / timeconst^2, and MuJoCo Warp raises a time constant below 2 dt to 2 dt, so validation
    refuses one. 0.01 = 2 dt, stiffer than MuJoCo's 0.02: smaller hinge gaps at the same solver
    iterations and walking (``docs/results/README.md``). The shipped policies trained at 0.02 and
    keep it in their scenario."""
    hinge_solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    """MuJoCo ``solimp`` (d0, d_width, width [m], midpoint, power) of the same rows; MuJoCo's
    default."""

    def solver_options(self) -> dict:
        """Keyword arguments of ``newton.solvers.SolverMuJoCo`` for the solver itself (the
        simulator and the exported MJCF share them)."""
        return {"solver": self.solver, "integrator": self.integrator, "cone": self.cone,
                "iterations": self.iterations, "ls_iterations": self.ls_iterations, "impratio": self.impratio,
                "tolerance": self.tolerance, "ls_tolerance": self.ls_tolerance}


@dataclass(frozen=True)
class ContactConfig:
    """Contact detection and the solver's per-world room for constraint rows and contacts."""

    njmax_per_robot: int = 60
    """Constraint rows per robot (plus ``njmax_base``); the default njmax of
    MuJoCo Warp (64 per world) overflows and the team collapses."""
    njmax_base: int = 40
    nconmax_per_robot: int = 16
    """Contacts per robot (plus ``nconmax_base``)."""
    nconmax_base: int = 16
    contact_gap: float = 0.01
    """Contact detection gap [m]. Newton's default of 0.1 lets bodies fall through
    heightfields finer than twice their radius."""
    terrain_collider: str = "cells"
    """Contacts with non-flat terrain. ``"cells"``: computed from the known cell heights
    (``newtoncarry/sim/terrain_collider.py``: spheres exact, other geoms by proxy spheres) and fed
    to the solver with Newton's pipeline for the other pairs. ``"mujoco"``: MuJoCo Warp's
    heightfield collider, unsound in 3.17 (``docs/terrain-contacts.md``). Flat terrain always
    uses the ground plane and MuJoCo's plane colliders."""
    terrain_contacts_per_robot: int = 32
    """Terrain contacts a world may hold per robot with ``"cells"`` (feet, legs, base); a world
    beyond it drops the rest and reports the contact-overflow bit."""
    terrain_contacts_base: int = 16
    """Terrain contacts a world may hold besides the robots' (the payload)."""
    proxy_spacing: float = 0.1
    """Distance [m] between the proxy spheres of a box with ``"cells"`` (capsules and
    cylinders: at most their radius and this): the cell size, so that no cell fits between
    two spheres unseen."""

    def njmax(self, num_robots: int) -> int:
        return self.njmax_per_robot * num_robots + self.njmax_base

    def nconmax(self, num_robots: int) -> int:
        return self.nconmax_per_robot * num_robots + self.nconmax_base

    def terrain_contacts(self, num_robots: int) -> int:
        return self.terrain_contacts_per_robot * num_robots + self.terrain_contacts_base


@dataclass(frozen=True)
class CaptureConfig:
    """How the control step is captured as a graph (``newtoncarry.sim.bridge``)."""

    use_graph: bool = True
    """Capture the control step (all substeps) in a Warp graph; on CPU it is faster than eager
    stepping and bit-identical to it."""
    graph_mode: str = "warp"
    """Who captures the physics callable on CUDA. ``"warp"``: Warp captures it and the jitted step
    launches that graph (MuJoCo Warp's solver stops early per step). ``"xla"``: XLA records it into
    its own command buffer, so the whole jitted step is one CUDA graph; the solver then runs all
    ``iterations`` and MuJoCo Warp's scratch stays allocated. Their speeds:
    ``docs/results/README.md``. Ignored on CPU."""


@dataclass(frozen=True)
class SimConfig:
    """The simulation: time stepping and device, with the solver, contacts and graph capture in
    sections (``model.sim.mujoco.iterations``; the keys from before the split still load, see
    ``newtoncarry.overrides.MOVED``)."""

    dt: float = 0.005
    """Physics timestep [s]."""
    substeps: int = 4
    """Physics steps per control step: 4 x 5 ms = 50 Hz control."""
    settle_time: float = 1.0
    """[s] At build, the team settles this long under the default targets; resets then
    spawn in that equilibrium. 0 spawns in the nominal stance (which sags under load)."""
    device: str | None = None
    """Warp device ('cpu', 'cuda:0', ...); None picks Warp's default."""
    mujoco: MujocoConfig = field(default_factory=MujocoConfig)
    contacts: ContactConfig = field(default_factory=ContactConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)

@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to build one batch of worlds."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    team: TeamConfig = field(default_factory=TeamConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    num_worlds: int = 16
    """Number of parallel worlds W (one team each)."""


def validate_model_config(cfg: ModelConfig) -> None:
    """Raise one clear ``ValueError`` for a configuration the simulation cannot hold."""
    n = cfg.team.num_robots
    if not isinstance(n, int) or not MIN_ROBOTS <= n <= MAX_ROBOTS:
        raise ValueError(f"num_robots must be an integer in {MIN_ROBOTS}..{MAX_ROBOTS}, got {n!r}")
    if not cfg.team.payload_mass > 0.0:
        raise ValueError(f"payload_mass must be > 0 kg, got {cfg.team.payload_mass!r}")
    if cfg.team.payload_size is not None and (
        len(cfg.team.payload_size) != 3 or min(cfg.team.payload_size) <= 0.0
    ):
        raise ValueError(f"payload_size must be three positive extents (x, y, z), got {cfg.team.payload_size!r}")
    if cfg.team.hinge_axis not in ("x", "y"):
        raise ValueError(f"hinge_axis must be 'x' or 'y', got {cfg.team.hinge_axis!r}")
    if cfg.terrain.kind not in TERRAIN_CHOICES:
        raise ValueError(f"unknown terrain {cfg.terrain.kind!r}; choose one of {TERRAIN_CHOICES}")
    weights = cfg.terrain.column_weights
    columns = TERRAIN_COLUMNS[cfg.terrain.kind]
    if weights and (len(weights) != len(columns) or min(weights) < 0.0 or not sum(weights) > 0.0):
        raise ValueError(f"terrain.column_weights needs {len(columns)} non-negative weights with a positive sum, "
                         f"one per column {columns}, got {weights} (empty for equal shares)")
    if cfg.terrain.num_levels < 1:
        raise ValueError(f"terrain.num_levels must be >= 1, got {cfg.terrain.num_levels}")
    if cfg.num_worlds < 1:
        raise ValueError(f"num_worlds must be >= 1, got {cfg.num_worlds}")
    if cfg.sim.substeps < 1 or cfg.sim.dt <= 0.0:
        raise ValueError(f"need substeps >= 1 and dt > 0, got {cfg.sim.substeps}, {cfg.sim.dt}")
    _validate_hinge_params(cfg.sim)
    capture, contacts = cfg.sim.capture, cfg.sim.contacts
    if capture.graph_mode not in GRAPH_MODES:
        raise ValueError(f"sim.capture.graph_mode must be one of {tuple(GRAPH_MODES)}, got {capture.graph_mode!r}")
    if contacts.terrain_collider not in TERRAIN_COLLIDERS:
        raise ValueError(f"sim.contacts.terrain_collider must be one of {TERRAIN_COLLIDERS}, "
                         f"got {contacts.terrain_collider!r}")
    if capture.use_graph and cfg.sim.substeps % 2:
        # Graph replay must end on the state buffer it started from (double buffering).
        raise ValueError(f"use_graph needs an even number of substeps, got {cfg.sim.substeps}")


def _validate_hinge_params(sim: SimConfig) -> None:
    ref, imp = tuple(sim.mujoco.hinge_solref), tuple(sim.mujoco.hinge_solimp)
    # MuJoCo's direct format (negative values) is not supported: time constant and damping ratio only.
    if len(ref) != 2 or not ref[0] >= 2.0 * sim.dt or not ref[1] > 0.0 or not all(map(math.isfinite, ref)):
        raise ValueError(f"sim.mujoco.hinge_solref must be (timeconst, dampratio) with timeconst >= 2 dt = "
                         f"{2.0 * sim.dt:g} s (MuJoCo Warp raises a smaller one to 2 dt) and dampratio > 0, "
                         f"got {sim.mujoco.hinge_solref!r}")
    if (len(imp) != 5 or not all(0.0 < d < 1.0 for d in (imp[0], imp[1], imp[3]))
            or not imp[2] > 0.0 or not 1.0 <= imp[4] < math.inf):
        raise ValueError(f"sim.mujoco.hinge_solimp must be (d0, d_width, width, midpoint, power) with d0, d_width "
                         f"and midpoint in (0, 1), width > 0 and power >= 1, got {sim.mujoco.hinge_solimp!r}")


# ----------------------------------------------------------------------------------------
# The MDP (``newtoncarry/env.py``): paper Section III.


@dataclass(frozen=True)
class RewardConfig:
    """Table III weights. Each weight multiplies its term (``rewards.py``) and the
    control dt (0.02 s), as legged_gym does; a zero weight skips the term."""

    lin_vel_xy: float = 1.0
    """exp(-|e_xy|^2 / sigma), x and y in one term (legged_gym, Isaac Lab, Playground). Table III
    writes one term per axis (``lin_vel_x``, ``lin_vel_y`` at 1, 0 here): with them a motionless
    team keeps most of the tracking reward (``docs/design.md``)."""
    lin_vel_x: float = 0.0
    lin_vel_y: float = 0.0
    ang_vel_z: float = 0.5
    """Yaw-rate tracking at half the xy weight (legged_gym); Table III: 1."""
    lin_vel_z: float = -2.0
    ang_vel_xy: float = -0.02
    payload_orientation: float = -2.0
    robot_orientation: float = -1.0
    base_height: float = -1.0
    torques: float = -0.00002
    dof_acc: float = -2.5e-7
    torque_limits: float = -0.5
    action_rate: float = -0.01
    collision: float = -1.0
    termination: float = -1.0
    feet_air_time: float = 1.0
    """Rudin et al.'s term; the paper adds it without a scale, legged_gym uses 1.0."""
    feet_clearance: float = 0.0
    """Not in Table III (off): |clearance - target| x sqrt(|v_xy|) summed over the feet, a moving
    foot away from ``feet_clearance_target`` (MuJoCo Playground's Go1 and Go2 joystick envs). A
    lever for the 10 cm cells, where swings lift 9.5 cm (``eval.diagnose.falls``)."""
    tracking_sigma: float = 0.25
    """exp(-err^2 / sigma) for the tracking terms. Table III writes sigma = 1, under which perfect
    tracking beats standing by only ~16 % of the per-step reward; 0.25 as in legged_gym."""
    vertical_motion_of: str = "payload"
    """Whose vertical velocity and roll/pitch rates are penalized: 'payload' (the text
    of Section III-C, default) or 'base' (Table III's V_bz, w_bx, w_by, summed over robots)."""
    base_height_target: float = 0.50
    """h_b* [m] above the terrain; the default stance settles at about 0.45-0.48 m under
    load with kp = 80."""
    soft_torque_limit: float = 0.9
    """Torques above this fraction of the limit are penalized by ``torque_limits``."""
    feet_air_time_target: float = 0.2
    """Air time rewarded above this many seconds [s]. Rudin et al.'s 0.5 s charges every short
    early step, while feet that never lift cost nothing."""
    feet_clearance_target: float = 0.1
    """Height [m] of a moving foot's lowest point above the terrain under it that
    ``feet_clearance`` asks for (Playground's Go1: 0.1 m above the floor, at a weight of -2)."""
    per_robot_reduction: str = "mean"
    """How per-robot penalties combine over the team: 'mean' keeps the balance against the
    team's tracking reward the same for every N; 'sum' is the table read literally."""
    only_positive_total: bool = True
    """Clip the sum of all terms but ``termination`` at zero, then add ``termination``
    (legged_gym's ``only_positive_rewards``). While the per-step total is negative, falling
    over early is the best policy (``docs/design.md``)."""


@dataclass(frozen=True)
class CommandConfig:
    """Payload velocity commands, sampled uniformly per world at reset and at 20 s."""

    max_lin_vel_x: float = 1.0
    max_lin_vel_y: float = 0.5
    max_ang_vel_z: float = 0.5
    num_levels: int = 5
    """Command curriculum levels; level l samples from (l + 1) / num_levels of the max range."""
    curriculum: bool = False
    """Promote / demote the command level per world. Off by default: a motionless team passes
    the promotion threshold at the low levels, where walking is worth almost nothing, so the
    policy settles into standing; off, every world samples the top level's ranges (legged_gym's
    default)."""
    min_lin_speed: float = 0.2
    """xy commands slower than this [m/s] are set to zero (legged_gym): the disc of 0.2 m/s covers
    pi 0.2^2 / (2 x 1) m^2/s^2 = 6 % of the top level's xy range, so those episodes teach standing."""
    initial_level: int = 0
    """Start level with ``curriculum``; without it every world is at the top level."""
    promote_threshold: float = 0.8
    """Promote when the episode's mean tracking reward exceeds this fraction of its max (1)."""
    mean_over_full_episode: bool = True
    """The episode's mean tracking is its sum over the full episode length (30 s), as in
    legged_gym, so that an episode that ends early counts its missing steps as zero; divided by
    the steps run (``False``) it promotes teams that fall early (``docs/design.md``)."""
    demote_threshold: float = 0.4
    resample_time: float = 20.0
    """[s]"""

    @property
    def maxima(self) -> tuple[float, float, float]:
        """(V_lx, V_ly, omega_lz) half-widths of the top level's ranges."""
        return (self.max_lin_vel_x, self.max_lin_vel_y, self.max_ang_vel_z)

    def range_fraction(self, level):
        """Share of :attr:`maxima` that ``level`` samples from (a number or an array)."""
        return (level + 1.0) / self.num_levels


@dataclass(frozen=True)
class CurriculumConfig:
    terrain_promote: float = 0.8
    """Promote to the next row when the distance travelled exceeds this fraction of the
    commanded distance (|v*| x episode time)."""
    terrain_demote: float = 0.5
    terrain_distance: str = "along_command"
    """What counts as travelled: ``"along_command"``, the distance covered along the commanded
    direction in the payload frame (the walking metric ``progress_m``), or ``"displacement"``, the
    straight line from the spawn point (legged_gym's measure). Yaw-rate commands curve the path
    and the 20 s resample turns it, so a perfect tracker's displacement is a median 37 % of the
    commanded distance and demotes it in 67 % of its episodes (``docs/design.md``)."""
    min_command_distance: float = 0.5
    """Episodes whose commanded distance is shorter than this [m] keep their level: the
    rule says nothing about standing still."""
    initial_max_level: int = 0
    """Terrain levels at the start are drawn from initial_min_level..initial_max_level."""
    initial_min_level: int = 0
    """Evaluations set both to the hardest row, so that no world starts on an easier one."""


@dataclass(frozen=True)
class RandomizationConfig:
    friction_range: tuple[float, float] = (0.5, 1.25)
    payload_mass_range: tuple[float, float] = (5.0, 25.0)
    """15 +- 10 kg."""
    push_time: float = 15.0
    """[s] into the episode."""
    push_speed_range: tuple[float, float] = (0.0, 1.0)
    push_direction: str = "horizontal"
    """'horizontal' (uniform azimuth), 'sphere' (uniform on the unit sphere) or 'fixed'
    (``push_vector``'s direction, for disturbance experiments)."""
    push_vector: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """World-frame direction of the push with ``push_direction='fixed'`` (normalized)."""
    spawn_jitter: float = 0.5
    """Spawn offset from the tile centre, uniform in [-j, j]^2 [m]."""
    spawn_yaw: bool = True
    """Random team heading at reset."""


@dataclass(frozen=True)
class EnvConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    episode_length: float = 30.0
    """[s]; reaching it truncates (not a failure: PPO bootstraps it)."""
    action_scale: float = 0.5
    """Leg joint target = default pose + action_scale x action (legged_gym: 0.5)."""
    arm_action_scale: float = 0.1
    """The same for the four arm joints. Smaller than the legs': with kp 300 one action unit at
    0.5 is 150 N m against an 80 N m limit, so exploring legs would saturate the arms."""
    clip_actions: float = 10.0
    hinge_break_distance: float = 0.05
    """A hinge whose tip-anchor error exceeds this [m] is torn open: terminal."""
    divergence_speed: float = 10.0
    """[m/s] A payload or robot base faster than this means the solver diverged (a walking team
    stays under 2 m/s, the largest push is 3.5 m/s): terminal, and the step's read-out is not
    counted in the walking metrics."""
    terrain_edge_margin: float = 1.0
    """[m] A team whose payload or any base comes this close to the terrain grid's edge is
    truncated (Isaac Lab's ``terrain_out_of_bounds``): off the grid there is no ground, and a
    team that walked there fell and read as ``diverged``. Not a failure: PPO bootstraps it. An
    all-flat grid is a ground plane without an edge."""
    contact_threshold: float = 1.0
    """Ground force [N] above which base, leg or payload count as touching."""
    random_initial_time: bool = True
    """Start the first episodes at random times so that the worlds do not all time out
    together (rsl_rl's init_at_random_ep_len)."""
    lin_vel_scale: float = 2.0
    """Observation scales (legged_gym's): base linear velocity and commands."""
    ang_vel_scale: float = 0.25
    dof_vel_scale: float = 0.05
    height_scan_offset: float = 0.5
    """Scan observation = clip(terrain - base + offset, +-clip) x scale (legged_gym's
    measured heights): near zero on flat ground at the stance height."""
    height_scan_clip: float = 1.0
    """[m], before scaling."""
    height_scan_scale: float = 5.0


def validate_env_config(cfg: EnvConfig) -> None:
    """Raise one clear ``ValueError`` for an environment configuration that cannot run (the
    model's checks included); the only place where configs are validated."""
    validate_model_config(cfg.model)
    rc = cfg.randomization
    lo, hi = rc.payload_mass_range
    if not 0.0 < lo <= hi:
        raise ValueError(f"payload_mass_range must satisfy 0 < low <= high, got {rc.payload_mass_range}")
    if not 0.0 <= rc.friction_range[0] <= rc.friction_range[1]:
        raise ValueError(f"friction_range must satisfy 0 <= low <= high, got {rc.friction_range}")
    if rc.push_direction not in ("horizontal", "sphere", "fixed"):
        raise ValueError(f"push_direction must be 'horizontal', 'sphere' or 'fixed', got {rc.push_direction!r}")
    if rc.push_direction == "fixed" and (len(rc.push_vector) != 3 or not any(rc.push_vector)):
        raise ValueError(f"push_vector must be a non-zero 3-vector, got {rc.push_vector!r}")
    if cfg.rewards.vertical_motion_of not in ("payload", "base"):
        raise ValueError(f"vertical_motion_of must be 'payload' or 'base', got {cfg.rewards.vertical_motion_of!r}")
    cc = cfg.curriculum
    if cc.terrain_distance not in TERRAIN_DISTANCES:
        raise ValueError(f"curriculum.terrain_distance must be one of {TERRAIN_DISTANCES}, got {cc.terrain_distance!r}")
    if not 0.0 <= cc.terrain_demote <= cc.terrain_promote:
        raise ValueError(f"curriculum thresholds must satisfy 0 <= terrain_demote <= terrain_promote, got "
                         f"{cc.terrain_demote} and {cc.terrain_promote}")
    if not 0 <= cc.initial_min_level <= cc.initial_max_level:
        raise ValueError(f"curriculum levels must satisfy 0 <= initial_min_level <= initial_max_level, got "
                         f"{cc.initial_min_level} and {cc.initial_max_level}")
    if cfg.terrain_edge_margin < 0.0:
        raise ValueError(f"terrain_edge_margin must be >= 0 m, got {cfg.terrain_edge_margin}")
    if cfg.episode_length <= 0:
        raise ValueError(f"episode_length must be > 0, got {cfg.episode_length}")
    if cfg.rewards.tracking_sigma <= 0.0:
        raise ValueError(f"rewards.tracking_sigma must be > 0 (exp(-err^2 / sigma)), got {cfg.rewards.tracking_sigma}")
    if not 0.0 < cfg.rewards.soft_torque_limit <= 1.0:
        raise ValueError(f"rewards.soft_torque_limit must be in (0, 1], got {cfg.rewards.soft_torque_limit}")
    if cfg.rewards.feet_air_time_target < 0.0:
        raise ValueError(f"rewards.feet_air_time_target must be >= 0 s, got {cfg.rewards.feet_air_time_target}")
    if cfg.rewards.per_robot_reduction not in ("mean", "sum"):
        raise ValueError(f"per_robot_reduction must be 'mean' or 'sum', got {cfg.rewards.per_robot_reduction!r}")
    if cfg.commands.min_lin_speed < 0.0:
        raise ValueError(f"commands.min_lin_speed must be >= 0 m/s, got {cfg.commands.min_lin_speed}")
    if not 0 <= cfg.commands.initial_level < cfg.commands.num_levels:
        raise ValueError(f"commands.initial_level must be in 0..{cfg.commands.num_levels - 1}, "
                         f"got {cfg.commands.initial_level}")
    if cfg.height_scan_clip <= 0.0 or cfg.height_scan_scale <= 0.0:
        raise ValueError(f"height_scan_clip and height_scan_scale must be > 0, got "
                         f"{cfg.height_scan_clip}, {cfg.height_scan_scale}")
