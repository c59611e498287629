"""Closed-loop grasp-and-lift episodes: perception -> shape estimate -> controller -> PyBullet.

A queue of episodes runs on ``slots`` environments (one :class:`~torch_gpis.sim.scene.Scene`,
i.e. one DIRECT client, each): every control tick reads all joint states and pads, makes **one**
batched :meth:`ReachGraspController.step` call for the environments that reach, sends the new
joints as position targets and advances every world by ``control_dt``; a slot whose episode
ends takes the next episode of the queue at once (continuous batching, docs/episodes.md).
Phases per environment:

1. *perceive*: the stereo camera renders the scene (the arm parked upright, out of the view,
   as a robot looks before it reaches; the arm is then placed at its start posture) and the
   shape source builds the estimate. ``parametric`` (the paper's baseline) is told the true
   class (:mod:`torch_gpis.sim.perception`); the GP sources see only the depth and
   segmentation images, the camera pose and the table (:mod:`torch_gpis.sim.camera_gp`), and
   the approach point is the estimate's centre. With ``start_over`` (GP sources) the start
   posture is the home pose moved over the estimate, so the reach comes down from above.
1b. *explore* (``camera+explore``): ``touches`` guarded fingertip touches of the next-best
   targets (:func:`~torch_gpis.control.touch_targets.touch_targets`); each contact enters the
   GP through the pad model, each miss as free space (docs/episodes.md).
2. *reach*: the paper's controller (Algorithm 1) from the measured joints, driven on the
   estimate moved out by a standoff (``standoff``/``round_standoff`` on a parametric shape;
   ``gp_standoff`` on a GP, through :class:`~torch_gpis.sim.standoff.StandoffPotential`): a
   phalanx is thicker than its tip point, and a fingertip that lands on the object and slides
   along it tips a box over or rolls a ball away. With ``camera+touch``, every pad contact that
   moved more than ``touch_spacing`` since the pad's last observation is added to that
   environment's GP (:meth:`Posterior.update`, the pad model of :mod:`torch_gpis.sim.tactile`).
   Reach ends at a pad force of ``contact_force`` (the baseline also stops at any link's force
   and when the object moved by ``moved_limit``, simulator ground truth it may read), or after
   ``max_reach_ticks``.
3. *guard* (GP sources): the controller has converged on the estimate (fingertips within
   ``converge_tip`` of the driven surface, joints at rest) but no pad touches. The first
   guarded move shrinks the standoff by ``guard_step`` per tick, so every tip keeps going
   towards the estimate (right where the tips surround the object) until a pad touches (then
   *close*) or the tips are ``guard_margin`` inside it. A retry (after the tips' positions
   entered the GP as free space and the reach resumed, ``guard_retries`` times) moves the hand
   straight on along its approach axis (palm to fingertips), ``guard_step`` per tick, by
   damped least squares (a one-view estimate can be flat for centimetres above a face, where
   a controller driven deeper stalls), until a pad touches, the hand has travelled
   ``guard_travel`` or a fingertip is ``guard_table`` above the table. After the last miss
   the hand closes where it is.
4. *close*: the arm holds; each finger whose pressure is still below ``pressure_threshold``
   flexes its proximal joint by ``close_rate`` per tick (touch updates continue). A finger that
   passes the threshold keeps its target ``grip_lead`` beyond that posture, so its motor goes
   on squeezing up to its force limit (a position motor pushes only while its target leads).
   Closing ends when every finger passed the threshold, is blocked (its target leads the
   measured joint by ``blocked_lead`` of ``max_lead``) or at its joint limit; ``max_close_ticks``
   is only a safety cap (``closing_timed_out`` records that no finger passed).
5. *lift*: the hand rises ``lift_height`` (a cosine profile over ``lift_time``; arm joints from
   damped least squares on three hand points, so the hand translates without turning), the
   fingers keep their targets.
6. *hold*: ``hold_time`` with constant targets. Success: the object is at least
   ``success_fraction * lift_height`` above its start and does not touch the table.

Regrasp: a closing without a pressed finger, or a lift or hold that loses the object (read from
the pads), opens the hand, backs it off (*retreat*) and reaches again from the refined estimate,
up to ``attempts`` attempts; ``Outcome.attempts`` records each. With ``set_down``, a lift
that lost the object first *sets it down*: the hand goes back down by the height it rose (less
``set_down_margin``) with the grip held, and only then opens.

Grasp quality: the pad reading at the start of the lift (the end of closing) gives the
Ferrari-Canny ``epsilon`` of the sensed grasp (:mod:`torch_gpis.geometry.grasp_quality`; the
pad model's contacts, inward normals, the assumed ``grasp_friction``, torques about the
contacts' centroid), one batched call for all environments, and ``epsilon_true`` from PyBullet's
exact contacts and friction as a diagnostic.

A simulator failure of one environment (lost connection, NaN state, object thrown off the
table) ends that environment's episode with a recorded reason; the others go on. Episodes are
deterministic for a seed: the camera noise of episode ``b`` is drawn from a generator seeded
with its own ``seeds[b]`` when given, else with ``seed + 1000 b``, and the physics is
deterministic (``deterministicOverlappingPairs``). An episode's outcome does not depend on its
batch mates or on ``slots``: each row of the estimate is its own batch-`(1,)` potential
(:class:`~torch_gpis.sim.row_potential.RowPotential`) and the controller steps only the rows
that reach.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np
import pybullet as pb
import torch

from torch_gpis._validation import check_device
from torch_gpis.control import ControllerConfig, ReachGraspController
from torch_gpis.control.grasp_scorer import FEATURE_INPUTS, load_grasp_scorer
from torch_gpis.control.grasp_site import grasp_sites
from torch_gpis.control.robot import FINGERS, PADS, Robot
from torch_gpis.control.touch_targets import POLICIES as TOUCH_POLICIES
from torch_gpis.errors import InputDataError
from torch_gpis.geometry.grasp_quality import epsilon_quality
from torch_gpis.sensing import Observations
from torch_gpis.shapes import Box, Cylinder, Sphere
from torch_gpis.shapes.combinators import inflate
from torch_gpis.sim.camera import CameraConfig, Frame, observe, render
from torch_gpis.sim.camera_gp import batch_estimates, camera_estimate, free_space
from torch_gpis.sim.perception import SHAPE_SOURCES, TOUCH_SOURCES, fit_parametric
from torch_gpis.sim.row_potential import RowPotential
from torch_gpis.sim.scene import ObjectSpec, Scene, SceneConfig, on_table
from torch_gpis.sim.standoff import StandoffPotential
from torch_gpis.sim.tactile import (
    PAD_NORMAL_STD,
    PAD_POINT_STD,
    TactileReading,
    grasp_contacts,
    read_tactile,
)

REACH, GUARD, CLOSE, LIFT, HOLD, DONE, RETREAT, EXPLORE = range(8)
#: An epsilon at most this is qhull's round-off of 0: no force closure (as in
#: :func:`~torch_gpis.geometry.grasp_quality.force_closure`).
CLOSURE_TOL = 1e-9
# New phases are appended, so that the recorded phase numbers of the first six stay.
PHASES = ("reach", "guard", "close", "lift", "hold", "done", "retreat", "explore")
#: Phases whose ticks an outcome counts.
TICKED = tuple(p for p in PHASES if p != "done")
#: Rows and columns of a pad's cell map (:func:`~torch_gpis.sim.tactile.read_tactile`).
CELLS = (5, 3)
#: A touch target qualifies when the exploring pad faces its surface within 60 degrees.
FACING_COS = 0.5


@dataclass
class EpisodeConfig:
    """Settings of a batch of grasp-and-lift episodes.

    Attributes:
        shape_source: ``"parametric"``, ``"camera"``, ``"camera+touch"`` or
            ``"camera+explore"``.
        seed: Base seed of the camera noise.
        control_dt: Control period (s); the physics takes ``control_dt / time_step`` steps.
        max_reach_ticks: Tick limit of the reach phase (a GP source then starts its guarded
            move; the guarded move ends by itself within ``guard_travel / guard_step`` ticks
            per try).
        converge_tip: Fingertip distance (on the estimate, metres) that counts as arrived.
        converge_rest: Largest controller step (radians) that counts as at rest.
        max_close_ticks: Safety cap of the closing phase; closing ends when every finger is
            pressed, blocked or at its joint limit (flexing from the open hand to the limit
            takes about 60 ticks).
        close_rate: Finger flexion per closing tick (radians).
        distal_ratio: Distal joint motion per unit of proximal motion while closing; -1 keeps
            the distal pad's orientation (it then approaches a face flat), 0 flexes only the
            proximal joint, +1 curls the finger (its tip, not its pad, touches first).
        grip_lead: Lead of a finger's proximal target over its posture when it passed the
            threshold (radians): the motor keeps squeezing with up to its force limit.
        max_lead: Largest lead of a finger target over the measured joint (radians).
        pressure_threshold: Per-finger pressure that ends the closing (Pa).
        lift_height: Lift distance (metres).
        lift_time: Duration of the lift (s).
        hold_time: Duration of the hold (s).
        touch_spacing: New tactile observation when a pad's contact moved this far (metres).
        contact_force: Force (N) that ends the reach: the hand is at the object, and
            reaching further would push it away. GP sources read it from the pads only; the
            ``parametric`` baseline also from any hand link and from the object's motion
            (simulator ground truth, as it knows the object's class).
        standoff: The reach aims the fingertips this far off the estimated surface (metres);
            the closing makes the contact.
        round_standoff: The standoff when the fitted shape is a ball.
        gp_standoff: The standoff on a GP estimate: about a phalanx's half thickness (1 cm)
            plus the one-view estimate's error (1-2 cm); the guarded move closes the gap.
        gp_max_points: Budget of stereo points for the dense GP (the voxel rule of
            :func:`~torch_gpis.sim.camera_gp.voxel_subsample` picks them): 150 points with
            normals and their mirror images plus free space make about 1 500 rows, a
            factorisation of a fraction of a second.
        guard_step: GP sources: the guarded move shrinks the standoff (first try) or
            advances the hand along its approach (retries) this much per tick
            (metres; 4 cm/s, slow enough that the first pad contact stops the hand before
            it shoves the object).
        guard_margin: Margin past the estimated surface (metres) at which the first guarded
            move and an exploring touch give up (the one-view estimate's typical error).
        guard_travel: The guarded move along the approach gives up after this travel
            (metres): the standoff plus the one-view estimate's error on a face it saw
            obliquely.
        guard_table: ... or when a fingertip is this close above the table (metres).
        guard_retries: After a miss, the free space the fingertips swept is added to the GP
            and the reach resumes, at most this many times; then the hand closes.
        free_value: Distance (metres) credited to a fingertip's free-space observation after
            a miss (a lower bound: the tip saw no contact there).
        lift_ik_iterations: Most damped least-squares iterations per lift tick (joint limits
            need a few to hand the motion to the other joints).
        lift_ik_tolerance: ... which stop early once every hand point is within this
            distance (metres) of its target, far below the motors' millimetres of tracking
            error. A tick moves the points about 4 mm from the last command; the iterations
            leave 37, 4.6 and 0.8 um (medians), so two do (three forward kinematics with
            Jacobians, the last to check), not six.
        blocked_lead: A closing finger whose target leads its joint by this fraction of
            ``max_lead`` is blocked (its motor cannot follow: a link touches something).
        moved_limit: ``parametric`` only: object motion (metres, simulator ground truth) that
            ends the reach (reaching further would push the object away).
        success_fraction: Share of ``lift_height`` the object must rise (the rest is the
            give of a grasp under load).
        grasp_friction: Coulomb coefficient the sensed grasp quality assumes: PyBullet
            multiplies the two bodies' lateral frictions, pad rubber 1.0 times the default
            object's 0.8 (a robot does not know an object's own; ``epsilon_true`` uses it).
        quality_edges: Friction-cone edges per contact of the quality metric (8: the inscribed
            polygon keeps cos(pi/8) = 92 % of the cone's tangential force, 48 wrenches per
            grasp for qhull).
        attempts: Grasp attempts (item *regrasp* of docs/episodes.md): a closing that ends
            with no finger pressed or without force closure (``closure_check``), or a lift
            that loses the object (``slip_*``, from the pads only), opens the hand, backs it
            off and reaches again from the estimate refined by the contacts, at most this many
            attempts in all. None: 3. ``parametric`` retries too: its fitted shape learns
            nothing from a contact, but after a lost lift it is fitted again to a fresh look
            (``relook``), and a set-down object is often grasped the second time.
        touches: ``camera+explore``: exploratory touches before the reach (the explore
            phase of docs/episodes.md; 0 skips it).
        explore_approach: A touch starts this far off the estimated surface (metres) and moves
            along the inward normal at ``guard_step`` per tick until a pad feels
            ``contact_force`` or the tip is ``guard_margin`` past the estimate (a miss: free
            space at the tip); then it backs off to the start.
        explore_speed: Fingertip speed between touches (metres per tick).
        explore_ticks: Tick limit of one touch (then it is given up), and of the wait for the
            hand to settle into ``explore_hand`` before the next one (a finger the object
            blocks never settles; the next touch or the end of exploring starts anyway).
        explore_clearance: Touch targets lie at least this high above the table (metres).
        explore_lift: Between touches the fingertip rises this far above the estimate's top
            (metres).
        explore_lag: A fingertip this far (metres) plus one tick's motion from its last
            command is blocked (proprioception: a link without a pad touches something); the
            touch stops and backs off.
        explore_hand: Hand joints while exploring: ``explore_finger`` straight, the other two
            bent back out of its way; the knuckle at 45 degrees turns its pad to (+x, +y), the
            sides the camera (at +x, +y) does not see.
        explore_finger: The finger that touches. The hand keeps its start orientation (it
            translates, by the lift's IK), so a target qualifies when this finger's pad faces
            its surface within 60 degrees.
        explore_choices: Best targets asked of
            :func:`~torch_gpis.control.touch_targets.touch_targets` per touch (see
            ``explore_pad_filter``).
        explore_pad_filter: Where the pad's facing enters the choice. ``"after"`` (the
            default): the ``explore_choices`` best targets are chosen (greedily 2 cm apart),
            the first of them the pad faces is touched, and exploring ends when it faces none
            of them: the most uncertain places have moved where the pad cannot go (often a
            top). ``"before"``: only the targets the pad faces compete (``touch_targets``'s
            ``facing``), so exploring spends its budget on what the pad can reach. Measured
            (docs/episodes.md#exploring-with-grasp-sites): ``"before"`` makes more touches but
            lifts no more often (development set 249 against 256, fresh meshes 162 against
            162, paper objects fewer), so it is the choice for exploring the shape, not the
            default.
        explore_return: After the last touch the fingertip goes back (up over the estimate,
            across, down) to where exploring began, the start pose over the object, so the
            reach comes from above as without exploring; off, the reach starts where the last
            touch left the hand.
        explore_relook: With ``relook`` (and ``relook_moved``), after exploring (at least one
            touch made) the camera looks again; when the object moved (the fresh estimate's
            centre more than ``relook_moved`` from the estimate's) the reach takes the fresh
            camera estimate instead of the touched one. A touch can still push the object (a
            light one rolls on after the contact; a link without a pad meets it).
        explore_sample: While exploring, the joint targets move in equal parts over the tick's
            physics steps (not all at its first step, which the position servo follows at
            full speed) and the pads are read after every step (a tactile sensor samples
            faster than the control loop), not only at the tick's end: the first step whose
            pads feel ``contact_force`` holds the arm where it is (the guarded move's stop)
            and its reading is the tick's. Read only at the tick's end, a touch whose impulse
            sent a light object rolling within the tick felt nothing, and the tip went on
            pushing it, then recorded free space where it had been.
        touch_policy: How those targets are ordered: ``"variance"`` (the next-best touch),
            ``"integrated"`` (the touch that lowers the variance of the whole estimated
            surface most, :func:`~torch_gpis.control.touch_targets.touch_targets`) or
            ``"random"`` (the baseline: reachable candidates in a random order drawn from a
            generator seeded with the episode's seed plus 104729).
        closure_check: A closing whose sensed grasp (the pad model's contacts, as
            ``epsilon``) is not in force closure counts as failed and is retried. Off by
            default: on the development set many grasps with a sensed ``epsilon`` of 0 hold
            (the pad model's normals are the pads' own), and retrying them lost more lifts
            than it won (docs/episodes.md).
        slip_pressure: A finger presses while its pad pressure is at least this (Pa).
        slip_fraction: During the lift and the hold, the grasp is lost when the pads' summed
            force falls below this share of the force at the start of the lift, or fewer
            fingers press than ``min(2, pressing at the start)``.
        slip_ticks: ... for this many consecutive ticks (a single noisy reading is no slip).
        start_over: GP sources: the first reach starts from the home pose moved over the
            estimate (fingertips' centroid above its centre), so that it comes down onto the
            object from above; from the home pose itself (above the middle of the region) a
            reach for an object off to the side arrives at a slant, and one finger lands on a
            tall object's top rim. ``parametric`` keeps the home start.
        start_clearance: ... with the fingertips at least this far (metres) above the camera's
            top of the object.
        retreat_distance: A regrasp backs the hand off this far (metres) while the fingers
            open: straight up (``retreat_up``) or away from the estimate's centre.
        retreat_up: The retreat goes straight up, so the next reach comes down onto the object
            from above; away from the estimate's centre, the hand backs off along the slant it
            came in on and the next reach repeats the pinch that lost the object.
        retreat_time: Duration of that retreat (s; a cosine profile).
        set_down: After a lift or hold that lost the object, lower the hand with the grip held
            by the height it rose (from the commanded joints) less ``set_down_margin``, at the
            lift's speed, before it opens and retreats; a fingertip at ``guard_table`` above
            the table ends the lowering early. Off (the default): the hand opens where it lost
            the object. On the fresh paper seeds it tied (docs/episodes.md#a-lost-lift).
        set_down_margin: Height (m) above its grasp pose at which the lowering stops (an
            object that slipped down in the hand is not pushed into the table).
        relook: After a lift that lost the object, the camera looks again and the next
            attempt reaches on that fresh estimate (the object may have moved);
            ``parametric``, whose fit learns nothing from a contact, looks again after any
            failed attempt (a closing that pressed nothing may have pushed the object). None:
            on (also with ``record_data``, whose ``relook_*`` arrays keep the latest look that
            replaced the estimate, docs/evaluation.md#episode-data).
        relook_moved: GP sources, with ``relook``: after a failed closing (not a lost lift)
            the camera looks again too, and the fresh estimate replaces the refined one only
            if its centre is more than this (m) from the current estimate's (the closing
            pushed the object, so its contacts and free space describe a pose it left).
            None: no look after a failed closing.
        scorer: Path of a learned grasp scorer's checkpoint
            (:class:`~torch_gpis.control.grasp_scorer.GraspScorer`; GP sources only): a
            closing whose grasp scores below the checkpoint's threshold counts as failed and
            is retried (item *regrasp* of docs/episodes.md), from what the robot knows before
            lifting (docs/evaluation.md#a-learned-grasp-scorer). None: no such check.
        scorer_rejections: With ``scorer``: this many closings per episode that the scorer
            alone rejects are retried without using an attempt (a rejected grasp has not
            lifted, so the object is where it was: only a lift risks it). The retry still
            has an attempt record of its own. 0: every rejection uses an attempt.
        grasp_site: Every reach (the first and each regrasp's, and the one after exploring)
            aims the fingertips at grasp sites chosen from the estimate
            (:func:`~torch_gpis.control.grasp_site.grasp_sites`: beside the object across its
            smallest horizontal extent, thumb opposite the two fingers, at mid-height) with the
            controller's :class:`~torch_gpis.control.tasks.TipSite` variable; the guarded move
            shifts them inward with the standoff. Off: the reach is bit-identical to one
            without the variable. None: on for ``camera+touch`` and ``camera+explore``
            (measured, docs/episodes.md), off for the other sources (not measured).
        site_clearance: Lowest site height above the table (metres): a finger pointing down
            has its end face below its tip point (``f*_end``, 1.1 cm radius, 8 mm further).
        site_spacing: Distance between the two fingers' sites (metres).
        site_gap: With sites, the first guarded move shrinks the standoff until the sites are
            this far from the grasp centre (metres; at least ``guard_margin`` into the
            estimate): a one-view estimate is often centimetres too wide.
        site_max_height: Sites only for an estimate whose top is at most this above the table
            (metres; None: any). The plain reach fails on flat objects (the nearest surface of
            a palm above them is the top face); around a tall one its tips find the sides.
        site_regrasp: With grasp sites on, a regrasp (attempt 2 on) of an upright estimate
            taller than ``site_max_height`` gets sites too, at most ``site_top_depth`` below
            its top: its first attempt, without sites, took the hand's plain reach, whose tips
            find the top rim, and lost it (measured on the tall paper box, docs/episodes.md).
            Upright: taller than ``site_upright`` times its extent along its major horizontal
            axis; a can that fell over, pinched above its axis, rolls away. Off by default: on
            the fresh paper seed 91 it lifted 2 more boxes and 4 fewer cans than without
            (docs/episodes.md).
        site_upright: A one-view estimate is too long along its major axis (the 6 cm paper
            box came out 8-14 cm long at its regrasp site height, 1.3-2.3 times), so an
            estimate counts as upright when its height exceeds 0.75 of that length (the box,
            10 cm tall, passes; a fallen 12 cm can, 7 cm high, does not).
        site_top_depth: Largest depth of a tall estimate's regrasp sites below its top
            (metres): mid-height sites on a tall object are beyond a hand that comes from above.
        tip_variance: GP sources: uncertainty-aware fingertips (docs/episodes.md, section
            *Uncertainty-aware tips*). Every reaching tick the posterior variance of ``f`` at
            the three fingertips, over the slope squared (a distance variance ``var_d``, m^2,
            as the touch targets' scores), scales the precisions of each tip's potential and
            alignment variables by ``1 / (1 + var_d / tip_variance_scale^2)`` (``tip_scale``
            of :meth:`~torch_gpis.control.controller.ReachGraspController.step`): a tip is
            drawn to the estimate where it is confident and held by the other tasks (sites,
            palm, opposition) where it is not. Off: the reach is bit-identical to one without
            it. Ignored by ``parametric`` (a fitted shape has no variance). Off by default:
            on 60 meshes it won as many episodes as it lost (docs/episodes.md).
        tip_variance_scale: The posterior standard deviation of the distance (metres) at which
            a tip's precision halves: ``guard_margin``'s 1.5 cm, the one-view estimate's typical
            error, so a tip where the estimate is surer than that keeps most of its pull.
        record_frames: Render RGB frames at the phase changes (environment 0 only).
        record_data: Keep what each episode perceived and did as arrays
            (:attr:`EpisodeResult.data`, the fields of docs/evaluation.md#episode-data).
        record_trajectory: Keep the per-tick trajectory (:attr:`EpisodeResult.trajectory`;
            the evaluation, which keeps only outcomes, turns it off).
        device: Torch device of everything torch in an episode (``"cpu"`` or a CUDA device
            such as ``"cuda"``): the shape estimate and its touch updates, the kinematics,
            the controller, grasp sites and touch targets. PyBullet stays on the CPU; per tick
            the joint states and the pads' new contacts cross to the device and the joint
            commands back (docs/episodes.md#device).
        scene: Physics settings.
        camera: Camera settings.
        controller: Controller settings (its ``table_height`` is set from the scene).
    """

    shape_source: str = "parametric"
    seed: int = 0
    control_dt: float = 0.05
    max_reach_ticks: int = 160
    converge_tip: float = 0.004
    converge_rest: float = 0.004
    max_close_ticks: int = 120
    close_rate: float = 0.03
    max_lead: float = 0.15
    pressure_threshold: float = 3000.0
    lift_height: float = 0.10
    lift_time: float = 1.5
    hold_time: float = 2.0
    distal_ratio: float = 0.0
    grip_lead: float = 0.1
    touch_spacing: float = 0.003
    standoff: float = 0.015
    round_standoff: float = 0.025
    gp_standoff: float = 0.025
    gp_max_points: int = 150
    guard_step: float = 0.002
    guard_margin: float = 0.015
    guard_travel: float = 0.06
    guard_table: float = 0.008
    guard_retries: int = 1
    free_value: float = 0.005
    lift_ik_iterations: int = 6
    lift_ik_tolerance: float = 1e-5
    blocked_lead: float = 0.9
    moved_limit: float = 0.01
    success_fraction: float = 0.8
    contact_force: float = 0.1
    grasp_friction: float = 0.8
    quality_edges: int = 8
    attempts: int | None = None
    touches: int = 4
    explore_approach: float = 0.05
    explore_speed: float = 0.008
    explore_ticks: int = 150
    explore_clearance: float = 0.03
    explore_lift: float = 0.03
    explore_lag: float = 0.01
    explore_hand: tuple[float, ...] = (0.785, -1.5, 0.0, 0.0, 0.0, -1.5, 0.0)
    explore_finger: str = "f2"
    explore_choices: int = 8
    explore_return: bool = True
    explore_relook: bool = True
    explore_sample: bool = True
    explore_pad_filter: str = "after"
    touch_policy: str = "variance"
    closure_check: bool = False
    slip_pressure: float = 500.0
    slip_fraction: float = 0.2
    slip_ticks: int = 3
    start_over: bool = True
    start_clearance: float = 0.04
    retreat_distance: float = 0.06
    retreat_up: bool = True
    retreat_time: float = 1.0
    set_down: bool = False
    set_down_margin: float = 0.01
    relook: bool | None = None
    relook_moved: float | None = 0.01
    scorer: str | None = None
    scorer_rejections: int = 0
    grasp_site: bool | None = None
    site_clearance: float = 0.025
    site_spacing: float = 0.05
    site_max_height: float | None = 0.06
    site_gap: float = 0.01
    site_regrasp: bool = False
    site_top_depth: float = 0.025
    site_upright: float = 0.75
    tip_variance: bool = False
    tip_variance_scale: float = 0.015
    record_frames: bool = False
    record_data: bool = False
    record_trajectory: bool = True
    device: str = "cpu"
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    controller: ControllerConfig | None = None

    def __post_init__(self) -> None:
        if self.shape_source not in SHAPE_SOURCES:
            raise InputDataError(
                f"`shape_source` must be one of {SHAPE_SOURCES}, got {self.shape_source!r}"
            )
        for name in ("control_dt", "lift_time", "pressure_threshold", "close_rate"):
            if not getattr(self, name) > 0:
                raise InputDataError(f"`{name}` must be > 0, got {getattr(self, name)!r}")
        if self.hold_time < 0 or self.lift_height < 0:
            raise InputDataError("`hold_time` and `lift_height` must be >= 0")
        if self.lift_ik_iterations < 1 or not (
            math.isfinite(self.lift_ik_tolerance) and self.lift_ik_tolerance >= 0
        ):
            raise InputDataError(
                "`lift_ik_iterations` must be >= 1 and `lift_ik_tolerance` finite and >= 0, got "
                f"{self.lift_ik_iterations!r} and {self.lift_ik_tolerance!r}"
            )
        if not (math.isfinite(self.grasp_friction) and self.grasp_friction >= 0):
            raise InputDataError(f"`grasp_friction` must be >= 0, got {self.grasp_friction!r}")
        if self.quality_edges < 3:
            raise InputDataError(f"`quality_edges` must be >= 3, got {self.quality_edges!r}")
        if self.attempts is not None and not (
            isinstance(self.attempts, int) and self.attempts >= 1
        ):
            raise InputDataError(f"`attempts` must be an int >= 1 or None, got {self.attempts!r}")
        if self.touches < 0 or self.explore_ticks < 1 or not self.explore_speed > 0:
            raise InputDataError(
                "`touches` must be >= 0, `explore_ticks` >= 1 and `explore_speed` > 0"
            )
        if self.explore_pad_filter not in ("after", "before"):
            raise InputDataError(f"`explore_pad_filter` must be 'after' or 'before', got "
                                 f"{self.explore_pad_filter!r}")  # fmt: skip
        if self.touch_policy not in TOUCH_POLICIES:
            raise InputDataError(f"`touch_policy` must be one of {TOUCH_POLICIES}, got "
                                 f"{self.touch_policy!r}")  # fmt: skip
        if self.relook_moved is not None and not self.relook_moved >= 0:
            raise InputDataError(f"`relook_moved` must be >= 0 or None, got {self.relook_moved}")
        if not self.set_down_margin >= 0:
            raise InputDataError(f"`set_down_margin` must be >= 0, got {self.set_down_margin}")
        if not (math.isfinite(self.start_clearance) and self.start_clearance >= 0):
            raise InputDataError(f"`start_clearance` must be >= 0, got {self.start_clearance}")
        if self.slip_ticks < 1 or not self.retreat_time > 0 or self.retreat_distance < 0:
            raise InputDataError(
                "`slip_ticks` must be >= 1, `retreat_time` > 0 and `retreat_distance` >= 0"
            )
        if not (math.isfinite(self.tip_variance_scale) and self.tip_variance_scale > 0):
            raise InputDataError(
                f"`tip_variance_scale` must be > 0 (metres), got {self.tip_variance_scale!r}"
            )
        if not (isinstance(self.scorer_rejections, int) and self.scorer_rejections >= 0):
            raise InputDataError(
                f"`scorer_rejections` must be an int >= 0, got {self.scorer_rejections!r}"
            )
        if self.scorer is not None:
            if self.shape_source == "parametric":
                raise InputDataError("`scorer` needs a GP shape source, got 'parametric'")
            load_grasp_scorer(self.scorer)  # a bad path fails here, not at the first closing
        self.device = str(check_device("device", self.device, types=("cpu", "cuda")))

    @property
    def relooks(self) -> bool:
        """``relook`` resolved: on when None."""
        return True if self.relook is None else bool(self.relook)

    @property
    def uses_grasp_sites(self) -> bool:
        """``grasp_site`` resolved: on for the touch sources when None."""
        if self.grasp_site is None:
            return self.shape_source in TOUCH_SOURCES
        return bool(self.grasp_site)

    @property
    def max_attempts(self) -> int:
        """``attempts`` resolved: 3 when None."""
        if self.attempts is not None:
            return self.attempts
        return 3


@dataclass
class Outcome:
    """Result of one environment's episode (JSON-ready plain values).

    Attributes:
        success: Object lifted (at least ``success_fraction * lift_height``) and held off the
            table.
        reason: Why it failed (None on success).
        object, position, yaw, shape_source, seed: The episode's parameters.
        final_pressure: Pad pressures at the end of the hold `(6,)`, Pa (``PADS`` order).
        finger_pressure: Largest pad pressure per finger `(3,)`, Pa.
        contact_count: Hand-object contact points at the end.
        slip: Object displacement in the palm frame from the start of the lift to the end of
            the hold (metres); None if the episode never lifted.
        lift: Height the object rose (metres); None if the episode never lifted.
        time_to_contact: Simulated time of the first hand-object contact (s), or None.
        ticks: Control ticks spent in each phase.
        closing_timed_out: No finger passed the pressure threshold while closing.
        touch_observations: Tactile observations added to the GP (``camera+touch``).
        wall_time: Wall time of the ticks this environment was running in (s; shared with
            the batch it ran in).
        epsilon: Ferrari-Canny quality of the grasp at the start of the lift, from the pad
            model's contacts with ``grasp_friction`` (L1 wrench space, torques about the
            contacts' centroid over their largest distance from it; 0 without force
            closure); None if the episode never lifted.
        epsilon_true: The same from PyBullet's exact contact points, normals and friction
            (simulator diagnostic); None if the episode never lifted.
        force_closure: The sensed grasp is in force closure (``epsilon > 0``); None if the
            episode never lifted.
        attempts: One dict per grasp attempt, in order (the last one is the outcome above):
            ``attempt`` (1, 2, ...), ``reason`` (why it was given up, or the episode's reason
            for the last; None on success), ``touches`` (tactile observations it added),
            ``contacts`` (pad-model contact points ``[x, y, z]`` at the end of its closing),
            ``pressed`` (fingers above ``pressure_threshold`` then), ``epsilon`` (the sensed
            quality then, None if not computed), ``sites`` (its reach aimed at grasp sites) and
            ``ticks`` (per phase).
        explore: ``camera+explore``: ``targets`` (the touch targets ``[x, y, z]``, in order),
            ``normals`` (their estimated outward normals), ``scores`` (their posterior
            distance variances, m^2, when chosen), ``scores_after`` (the same at the end of
            the exploration), ``contacts`` (per target: a pad felt it), ``touches``
            (tactile observations the exploration added), ``moved`` (``explore_relook``:
            how far the fresh look's centre is from the estimate's, metres; None without a
            look) and ``replaced`` (the reach took that look's estimate); else None.
    """

    success: bool
    reason: str | None
    object: str
    position: list[float]
    yaw: float
    shape_source: str
    seed: int
    final_pressure: list[float]
    finger_pressure: list[float]
    contact_count: int
    slip: float | None
    lift: float | None
    time_to_contact: float | None
    ticks: dict[str, int]
    closing_timed_out: bool = False
    touch_observations: int = 0
    wall_time: float = 0.0
    epsilon: float | None = None
    epsilon_true: float | None = None
    force_closure: bool | None = None
    attempts: list[dict] = field(default_factory=list)
    explore: dict | None = None


@dataclass
class EpisodeResult:
    """Outcomes and the trajectory of a batch.

    Attributes:
        outcomes: One :class:`Outcome` per environment.
        trajectory: Arrays over each episode's own ticks ``T`` (the longest episode's; an
            episode's rows after its end are padded: ``phase`` DONE, ``q`` its last, the rest
            NaN) for the episodes that passed perception, in order: ``q`` `(T, B, Q)`,
            ``phase`` `(T, B)`, ``pressure`` `(T, B, 6)`, ``tip_f`` `(T, B, 3)` (the estimate's
            potential at the fingertips), ``object`` `(T, B, 3)`, ``time`` `(T,)`, and
            ``cost_<task>`` `(T, B)` (NaN where it did not reach); empty without
            ``record_trajectory``.
        frames: ``(label, Frame)`` pairs rendered for environment 0 when requested.
        tick_wall: Wall time of every tick of the batch (s).
        data: With ``record_data``, one dict of arrays per environment (camera observations,
            touches, joints, lift-off contacts; docs/evaluation.md#episode-data), else None.
    """

    outcomes: list[Outcome]
    trajectory: dict[str, np.ndarray]
    frames: list[tuple[str, Frame]]
    tick_wall: list[float]
    data: list[dict[str, np.ndarray]] | None = None


class _Env:
    """Bookkeeping of one environment."""

    def __init__(self, scene: Scene | None, spec: ObjectSpec) -> None:
        self.scene = scene
        # The record's labels, copied once: nothing after the scene is built reads the spec
        # (the GP sources must not, and the no-ground-truth test locks it).
        self.label = (spec.kind, [float(v) for v in spec.position], float(spec.yaw))
        self.spec = spec  # read again only by the parametric baseline (its class)
        self.phase = REACH
        self.reason: str | None = None
        self.ticks = {p: 0 for p in TICKED}
        self.retries = 0
        self.guard_misses = 0
        self.guard: tuple | None = None  # (hand points at its start, approach axis, travel)
        self.first_contact: float | None = None
        self.closing_timed_out = False
        self.touches = 0
        self.gripped: set[int] = set()
        self.last_touch: dict[int, np.ndarray] = {}
        self.lift_start: tuple | None = None
        self.object_z0 = 0.0
        self.object_ref = np.zeros(3)  # parametric: where the object was at the last look
        self.wall = 0.0
        self.success = False
        self.lifted: float | None = None
        self.slip: float | None = None
        self.final = None  # the TactileReading at the end of the hold
        self.grasp: TactileReading | None = None  # the reading at the start of the lift
        self.true_friction = 0.0  # PyBullet's pad-object coefficient (diagnostic)
        # Regrasp bookkeeping: ``ticks`` counts the current attempt, ``ticks_done`` the
        # earlier ones; ``log`` holds one record per finished attempt.
        self.attempt = 1
        self.free_rejections = 0  # scorer rejections that did not use an attempt
        self.sites = False  # the current attempt's reach aims at grasp sites
        self.log: list[dict] = []
        self.ticks_done = {p: 0 for p in TICKED}
        self.touches0 = 0  # touches before this attempt
        self.close_record: dict = {}
        self.lift_force0 = 0.0
        self.lift_fingers0 = 0
        self.slip_count = 0
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []  # ``camera``: for a regrasp
        self.retreat: tuple | None = None  # (hand points, unit direction) of a retreat
        self.set_down: tuple | None = None  # (hand points, drop, ticks) before a retreat
        self.set_down_drop: float | None = None  # the attempt's set-down (m), for its record
        self.retreat_tick0 = 0  # retreat ticks spent setting the object down
        self.given_up: str | None = None  # why the attempt being retreated from failed
        # Exploration: the record, the current touch (target, normal, waypoints, stage) and
        # the touches left.
        self.explore: dict | None = None
        self.touch: dict | None = None
        self.touches_left = 0
        self.explore_wait = 0  # ticks exploring waited for the hand to settle before a touch
        self.explore_frame: tuple | None = None  # hand points, tip, pad normal at the start
        self.touch_gen: torch.Generator | None = None  # touch_policy "random"
        self.felt: TactileReading | None = None  # explore_sample: the step that felt contact
        self.sent: list[float] | None = None  # the last joint targets sent (URDF joints)
        self.data: dict[str, list] = {}  # record_data: what the episode perceived and did
        self.tick = 0  # control ticks this episode has run
        self.traj: dict | None = None  # record_trajectory: per-tick lists
        self.outcome: Outcome | None = None  # set when the episode ends
        self.arrays: dict | None = None  # record_data: the episode's arrays, when it ends

    @property
    def phase_ticks(self) -> int:
        """Ticks counted by phase since the episode began (``ticks`` restarts each attempt).

        The clock of the recorded ticks (touches, free space, explore records); ``tick``
        counts the loop's ticks instead.
        """
        return sum(self.ticks.values()) + sum(self.ticks_done.values())

    def attempts_allowed(self, cfg: EpisodeConfig) -> int:
        """``max_attempts`` plus the scorer rejections that did not use an attempt."""
        return cfg.max_attempts + self.free_rejections

    def fail(self, reason: str) -> None:
        self.phase, self.reason = DONE, reason
        if self.scene is not None:
            self.scene.close()


def _bounding_radius(shape) -> torch.Tensor:
    """Radius `(1,)` of a sphere about a fitted shape's centre that holds it."""
    if isinstance(shape, Sphere):
        return shape.radius.reshape(1)
    if isinstance(shape, Box):
        return shape.half_extents.reshape(1, 3).norm(dim=-1)
    if isinstance(shape, Cylinder):
        return torch.hypot(shape.radius, shape.half_height).reshape(1)
    raise InputDataError(f"no bounding radius for a fitted {type(shape).__name__}")


def _shape_top(shape) -> torch.Tensor:
    """Top `(1,)` (world z) of a fitted shape."""
    z = shape.center.reshape(3)[2:]
    if isinstance(shape, Sphere):
        return z + shape.radius.reshape(1)
    if isinstance(shape, Box):
        return z + shape.half_extents.reshape(3)[2:]
    if isinstance(shape, Cylinder):
        return z + shape.half_height.reshape(1)
    raise InputDataError(f"no top for a fitted {type(shape).__name__}")


def _towards(touch: dict, goal: torch.Tensor, speed: float) -> bool:
    """Move a touch's commanded tip point ``speed`` towards ``goal``; True once there."""
    d = goal - touch["cmd"]
    n = float(d.norm())
    touch["cmd"] = goal.clone() if n <= speed else touch["cmd"] + d * (speed / n)
    return n <= speed


def _rows_gram(a: torch.Tensor) -> torch.Tensor:
    """``a @ a.mT`` `(k, m, m)` of ``a`` `(k, m, n)`, each row's sums in a fixed order.

    A batched matmul's result for one row depends on where the row lies in memory (the BLAS
    kernels differ for aligned and unaligned rows): a world's lift then differed in the last
    bit with its batch mates, which the physics amplified into a different outcome. Sums of
    elementwise products over ``n`` do not.
    """
    out = a[..., :, None, 0] * a[..., None, :, 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, None, j] * a[..., None, :, j]
    return out


def _rows_mT(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a.mT @ b`` `(k, n, 1)` of ``a`` `(k, m, n)`, ``b`` `(k, m, 1)`, as :func:`_rows_gram`."""
    prod = a * b
    out = prod[..., :1, :]
    for i in range(1, a.shape[-2]):
        out = out + prod[..., i : i + 1, :]
    return out.mT


def _faced(tt, i: int, pad: torch.Tensor) -> torch.Tensor:
    """`(K,)` bool: row ``i``'s valid touch targets the pad faces within 60 degrees.

    ``pad`` `(3,)` is the pad's normal; the target's outward normal must point against it.
    """
    return tt.valid[i] & (tt.normals[i] @ pad < -FACING_COS)


def _finger_joints(robot: Robot) -> list[list[int]]:
    return [[robot.joint_index(f"{f}_proximal_joint"), robot.joint_index(f"{f}_distal_joint")]
            for f in FINGERS]  # fmt: skip


def _object_in_palm(scene: Scene) -> np.ndarray:
    """Object position in the palm frame (metres)."""
    p, rot = scene.link_frame("palm_center")
    return (scene.object_pose()[0] - p) @ rot


def _scene_copy(spec: ObjectSpec) -> ObjectSpec:
    """The simulator's own copy of a spec (its scene is built when the episode starts)."""
    return ObjectSpec(kind=spec.kind, position=tuple(spec.position), yaw=spec.yaw,
                      size=spec.size, mass=spec.mass, friction=spec.friction)  # fmt: skip


class _Tick:
    """What one control tick gathers.

    The measured state, the controller's answer per row and the rows each batched move of the
    tick collects (filled by :meth:`GraspEpisodes._row_tick`).
    """

    def __init__(self, q_meas: torch.Tensor, readings: list, pos_now: np.ndarray) -> None:
        self.q_meas, self.readings, self.pos_now = q_meas, readings, pos_now
        self.res = None  # per row: q, tip_distance, dq (the reaching rows' from the controller)
        self.arrived: list[bool] = []  # per row: a reaching row converged on the estimate
        self.at_table: list[bool] | None = None  # per row: an axis-guarded row's tips at the table
        self.costs: dict[str, torch.Tensor] = {}  # per row, NaN where it did not reach
        self.reached: list[int] = []  # the rows the controller stepped
        self.actuate: list[int] = []  # rows whose world steps this tick
        self.missed: list[int] = []  # rows whose guarded move passed the estimate untouched
        self.lifting: list[tuple[int, float]] = []  # (row, height): one batched IK
        self.guarding: list[int] = []  # rows of a guarded move: one batched IK
        self.regrasp: list[tuple[int, str]] = []  # (row, why): attempts given up this tick
        self.retreating: list[tuple[int, float]] = []  # (row, share of the retreat done)
        self.lowering: list[tuple[int, float]] = []  # (row, height): setting an object down
        self.restarted: list[int] = []  # rows whose retreat ends: reach again
        self.exploring: list[int] = []  # rows touching the estimate: one batched IK


class GraspEpisodes:
    """Grasp-and-lift episodes on ``slots`` PyBullet clients, continuously batched.

    Every slot runs one episode at a time; all slots tick together (one batched controller
    call for the rows that reach), and a slot whose episode ends takes the next episode of the
    queue at once (a new scene, its perception, its row of the estimate and controller state
    replaced), so the batch never waits for its slowest member (docs/episodes.md#continuous-
    batching). An episode's outcome does not depend on its slot, its batch mates or ``slots``.

    Args:
        objects: One :class:`ObjectSpec` per episode, in queue order.
        config: Episode settings.
        robot: Kinematics (default a new :class:`~torch_gpis.control.robot.Robot`).
        gui: Show episode 0 in a PyBullet GUI (only one GUI client can exist).
        fault: Optional ``fault(tick, scenes)`` hook called before every tick with the slots'
            scenes (slot order), used by tests to inject simulator failures.
        seeds: The camera noise seed of every episode (default ``seed + 1000 b``).
        slots: Environments stepped together (default: every episode at once).
    """

    def __init__(
        self,
        objects: list[ObjectSpec],
        config: EpisodeConfig | None = None,
        robot: Robot | None = None,
        gui: bool = False,
        fault=None,
        seeds: list[int] | None = None,
        slots: int | None = None,
    ) -> None:
        if not objects:
            raise InputDataError("`objects` must hold at least one ObjectSpec")
        if seeds is not None and len(seeds) != len(objects):
            raise InputDataError(f"`seeds` must give one seed per object, got {len(seeds)}")
        if slots is not None and not (isinstance(slots, int) and slots >= 1):
            raise InputDataError(f"`slots` must be an int >= 1 or None, got {slots!r}")
        self.config = config if config is not None else EpisodeConfig()
        self.robot = robot if robot is not None else Robot()
        cc = self.config.controller or ControllerConfig()
        cc.table_height = self.config.scene.table_height
        self.controller = ReachGraspController(self.robot, cc)
        # The labels and the simulator's copy of every spec are read now; after that only the
        # parametric baseline reads a spec (its class).
        self._scene_specs = [_scene_copy(s) for s in objects]
        self.envs = [_Env(None, spec) for spec in objects]
        self.gui = gui
        self.fault = fault
        base = self.config.seed
        self.seeds = (
            list(seeds) if seeds is not None else [base + 1000 * b for b in range(len(objects))]
        )
        self.slots = min(slots or len(objects), len(objects))
        self.device = torch.device(self.config.device)
        self.fingers = _finger_joints(self.robot)
        # constant point indices, on the device once (a list index is copied there per call)
        index = {"dtype": torch.int64, "device": self.device}
        self.tip_index = torch.tensor(self.robot.index(*[f"{f}_tip" for f in FINGERS]), **index)
        self._lift_index = torch.tensor(self.robot.index(*self._LIFT_POINTS), **index)
        self._prox = torch.tensor([j[0] for j in self.fingers], **index)
        self.frames: list[tuple[str, Frame]] = []

    # -------------------------------------------------------------------------- perception
    def _perceive(self, b: int):
        """Build episode ``b``'s scene, render it and estimate the shape (None if that fails).

        ``parametric`` (the paper's baseline) fits the object's *true* class (a mesh object
        as a box). The GP sources see only the depth and segmentation images, the camera's
        pose and the table plane (:func:`~torch_gpis.sim.camera_gp.camera_estimate`). A
        failure ends the episode with its reason.
        """
        cfg, robot, env = self.config, self.robot, self.envs[b]
        try:
            env.scene = Scene(self._scene_specs[b], cfg.scene, robot=robot,
                              gui=self.gui and b == 0)  # fmt: skip
        except pb.error as exc:
            env.fail(f"simulator failed to build the scene: {exc}")
            return None
        if not env.scene.settled_on_table:
            z = env.scene.object_start[0][2] - cfg.scene.table_height
            env.fail(f"the object did not come to rest on the table (it fell off or through it "
                     f"while settling; its base ends {z:+.2f} m from the table top)")  # fmt: skip
            return None
        home = robot.home()
        try:
            o, frame = self._observe_parked(b, self.seeds[b])
            if b == 0 and cfg.record_frames:
                self.frames.append(("camera", frame))
            env.scene.place_robot(home)
            found = self._estimate(b, o, frame)
        except (pb.error, InputDataError) as exc:
            env.fail(f"perception failed: {exc}")
            return None
        self._record_camera(b, found)
        return found

    def _camera(self) -> CameraConfig:
        """The camera settings: a GP source keeps every pixel (its estimator picks points)."""
        cfg = self.config
        return cfg.camera if cfg.shape_source == "parametric" else replace(cfg.camera, max_points=0)

    def _observe_parked(self, b: int, seed: int):
        """Episode ``b``'s camera observation and frame, the arm moved out of the view first.

        The arm is left parked (upright); the caller puts it back.
        """
        park = self.robot.home()
        park[:7] = 0.0  # arm upright, out of the camera's view
        scene = self.envs[b].scene
        scene.reset_robot(park)
        return observe(scene, self._camera(), torch.Generator().manual_seed(seed))

    def _on_device(self, o: Observations) -> Observations:
        """A camera observation (drawn on the CPU, its noise from a CPU generator) on the device."""
        return replace(o, **{k: getattr(o, k).to(self.device) for k in o.__dataclass_fields__})

    def _estimate(self, b: int, o, frame):
        """Episode ``b``'s shape from its camera observation.

        The GP sources' class-free camera GP, or ``parametric``'s fit of the object's true
        class (a mesh as a box).
        """
        cfg = self.config
        if cfg.shape_source == "parametric":
            spec = self.envs[b].spec
            o = self._on_device(o)
            return fit_parametric(spec.kind if spec.is_primitive else "box", o.points, o.normals,
                                  cfg.scene.table_height)  # fmt: skip
        return camera_estimate(self._on_device(o), frame, self.envs[b].scene.object_id,
                               self._camera(), cfg.scene.table_height,
                               max_points=cfg.gp_max_points)  # fmt: skip

    def _standoff(self, shape) -> float:
        # A ball rolls away at the lightest touch of a phalanx's edge, so the hand keeps
        # further off a round estimate (the parametric baseline knows the class).
        cfg = self.config
        return cfg.round_standoff if isinstance(shape, Sphere) else cfg.standoff

    def _potential(self, i: int, found):
        """Row ``i``'s estimate (batch `(1,)`); sets its approach point, standoff and slope."""
        if self.config.shape_source == "parametric":
            self.offsets[i] = self._standoff(found)
            self.slopes[i] = 1.0
            self.approach[i] = found.center[0]
            member = inflate(found, self._standoff(found))
        else:
            self.offsets[i] = self.config.gp_standoff
            self.slopes[i] = found.normal_scale
            self.centers[i] = found.center
            self.radii[i] = found.radius
            self.tops[i] = found.top
            self.approach[i] = found.center
            member = batch_estimates([found])
        self.base_offsets[i] = self.offsets[i]
        return member

    def _choose_sites(self, i: int, driven, q: torch.Tensor) -> None:
        """Row ``i``'s grasp sites on its driven estimate (``grasp_site``; else none)."""
        self.site_scale[i] = 0.0
        self.site_depth[i] = 0.0
        env = self.envs[self.alive[i]]
        env.sites = False
        if not self.config.uses_grasp_sites:
            return
        if self.config.shape_source == "parametric":
            center, radius = driven.center.reshape(1, 3), _bounding_radius(driven)
            top = _shape_top(driven) - self.offsets[i : i + 1]  # the fit, less its inflation
        else:
            # The camera's top (its highest seen points): a one-view GP's zero level can
            # bulge centimetres above a flat object, and sites at that mid-height miss it.
            r = slice(i, i + 1)
            center, radius, top = self.centers[r], self.radii[r], self.tops[r]
        cfg = self.config
        height = float(top[0]) - cfg.scene.table_height
        depth = None
        if cfg.site_max_height is not None and height > cfg.site_max_height:
            if not cfg.site_regrasp or env.attempt == 1:
                return  # tall: no sites (and nothing computed)
            depth = cfg.site_top_depth  # a tall estimate's regrasp: sites near its top
        tips = self.robot.forward(q[None], jacobian=False).pos[:, self.tip_index]
        with torch.no_grad():
            found = grasp_sites(driven, center, radius, tips, cfg.scene.table_height,
                                self.offsets[i : i + 1], clearance=cfg.site_clearance,
                                spacing=cfg.site_spacing, top=top, depth=depth)  # fmt: skip
        if depth is not None and height <= cfg.site_upright * float(found.length[0]):
            return  # not upright (e.g. a can that fell over): pinched near its top, it rolls
        if bool(found.valid[0]):
            self.sites[i], self.site_out[i] = found.sites[0], found.outward[0]
            self.site_scale[i] = 1.0
            env.sites = True
            # The guarded move squeezes the sites towards each other until they are
            # ``site_gap`` from the grasp centre (the estimate may be too wide by more than
            # ``guard_margin``), not only ``guard_margin`` into the estimate.
            depth = ((found.sites[0] - found.center[0]) * found.outward[0]).sum(-1).amin()
            self.site_depth[i] = depth - self.offsets[i] - cfg.site_gap

    def _drive(self, potential, rows: list[int]):
        """What the controller sees for ``rows``: GPs moved out (the tips stop short)."""
        return self._driven(potential.take(rows), rows)

    def _driven(self, part, rows):
        """``part`` (the estimates of ``rows``, a list or slice) as the controller sees them."""
        if self.config.shape_source == "parametric":
            return part
        return StandoffPotential(part, self.slopes[rows], self.offsets[rows], self.centers[rows],
                                 self.radii[rows])  # fmt: skip

    # -------------------------------------------------------------------------------- run
    def run(self, on_outcome=None) -> EpisodeResult:
        """Run every episode to its end; never raises for a simulator failure.

        Args:
            on_outcome: Optional ``on_outcome(b, outcome, data)``, called as soon as episode
                ``b`` ends (``data`` its arrays with ``record_data``, else None).
        """
        self._on_outcome = on_outcome
        self._open()
        while any(self.envs[b].phase != DONE for b in self.alive):
            self._tick()
            self._refill()
        return self._result()

    def _open(self) -> None:
        """Row state for the slots; every slot takes its first episode."""
        cfg, robot, n = self.config, self.robot, self.slots
        f64 = {"dtype": torch.float64, "device": self.device}
        self.queue = list(range(len(self.envs)))[::-1]  # pop() takes the next episode
        self.alive: list[int] = []  # the episode each row (slot) runs
        self._alive = self.alive
        self.q_cmd = robot.home(n, like=torch.zeros((), **f64))
        self.velocity = torch.zeros_like(self.q_cmd)
        self.damping = torch.ones(n, **f64)
        self.approach = torch.zeros(n, 3, **f64)
        self.offsets = torch.zeros(n, **f64)
        self.base_offsets = torch.zeros(n, **f64)
        self.slopes = torch.ones(n, **f64)
        self.centers = torch.zeros(n, 3, **f64)
        self.radii = torch.ones(n, **f64)
        self.sites = torch.zeros(n, 3, 3, **f64)  # grasp sites at the base standoff
        self.site_out = torch.zeros(n, 3, 3, **f64)  # their outward directions
        self.site_scale = torch.zeros(n, **f64)  # 0: no sites for the row
        self.tops = torch.zeros(n, **f64)  # GP sources: the camera's top of the object
        self.site_depth = torch.zeros(n, **f64)  # how far a guarded move squeezes the sites
        self.tick_count = 0
        self.tick_wall: list[float] = []
        self._lo, self._hi = robot.limits(like=self.q_cmd)  # shared buffers: read only
        self._substeps = max(1, round(cfg.control_dt / cfg.scene.time_step))
        self._lift_ticks = max(1, round(cfg.lift_time / cfg.control_dt))
        self._retreat_ticks = max(1, round(cfg.retreat_time / cfg.control_dt))
        self._hold_ticks = round(cfg.hold_time / cfg.control_dt)
        members = []
        for i in range(n):
            member = self._fill(i)
            if member is None:
                break
            members.append(member)
        n = len(members)  # fewer when episodes failed before the controller
        for name in ("q_cmd", "velocity", "damping", "approach", "offsets", "base_offsets",
                     "slopes", "centers", "radii", "sites", "site_out", "site_scale",
                     "tops", "site_depth"):  # fmt: skip
            setattr(self, name, getattr(self, name)[:n])
        self.potential = RowPotential(members) if members else None

    def _fill(self, i: int):
        """Row ``i`` takes the next episode of the queue that passes perception.

        Returns its estimate (batch `(1,)`), or None when the queue has none left.
        """
        while self.queue:
            b = self.queue.pop()
            found = self._perceive(b)
            if found is None:
                self._close(b)
                continue
            if i < len(self.alive):
                self.alive[i] = b
            else:
                self.alive.append(b)
            member = self._potential(i, found)
            env = self.envs[b]
            env.object_z0 = float(env.scene.object_start[0][2])
            env.object_ref = np.asarray(env.scene.object_start[0], dtype=np.float64)
            env.traj = {"q": [], "phase": [], "pressure": [], "tip_f": [], "object": [],
                        "costs": []} if self.config.record_trajectory else None  # fmt: skip
            self.q_cmd[i] = self._start_pose(b, found)
            self.velocity[i] = 0.0
            self.damping[i] = 1.0
            self._choose_sites(i, self._driven(member, slice(i, i + 1)), self.q_cmd[i])
            if self.config.shape_source == "camera+explore" and self.config.touches > 0:
                if self._can_touch(i, member):
                    self._start_explore([i], self.q_cmd)
                else:  # nothing to touch: the hand does not move, a camera+touch episode
                    env.explore = {"targets": [], "normals": [], "scores": [], "contacts": [],
                                   "touches": 0, "ticks": [], "end_tick": 0}  # fmt: skip
            return member
        return None

    def _start_pose(self, b: int, found) -> torch.Tensor:
        """Episode ``b``'s joints `(Q,)` at the start of its first reach.

        The home pose; with ``start_over`` (GP sources) the home pose translated, by the lift's
        damped least squares on three hand points, so that the fingertips' centroid is above the
        estimate's centre, at least ``start_clearance`` above the camera's top of the object.
        The simulator puts the arm there, as it puts it back after the camera's look (no
        simulated time passes: a free-space move above the table).
        """
        cfg = self.config
        home = self.robot.home(like=self.q_cmd)
        if not cfg.start_over or cfg.shape_source == "parametric":
            return home
        pos = self.robot.forward(home[None], jacobian=False).pos[0]  # one FK: tips and hand
        tips, hand = pos[self.tip_index], pos[self._lift_index]
        centre = found.center.reshape(-1).to(home)
        shift = torch.zeros(3, dtype=home.dtype, device=home.device)
        shift[:2] = centre[:2] - tips[:, :2].mean(0)
        shift[2] = max(0.0, float(found.top) + cfg.start_clearance - float(tips[:, 2].min()))
        q = self._shift_ik(hand[None], home[None].clone(), shift[None])[0]
        try:
            self.envs[b].scene.place_robot(q.cpu())
        except pb.error as exc:
            self.envs[b].fail(f"lost connection to the simulator: {exc}")
        return q

    def _refill(self) -> None:
        """Every row whose episode ended takes the next one of the queue."""
        for i, b in enumerate(self.alive):
            if self.envs[b].phase == DONE and self.queue:
                member = self._fill(i)
                if member is not None:
                    self.potential = self.potential.replaced(i, member)

    def _tick(self) -> None:
        """One control tick of every running row."""
        cfg = self.config
        t0 = time.perf_counter()
        running = [i for i, b in enumerate(self.alive) if self.envs[b].phase != DONE]
        if self.fault is not None:
            self.fault(self.tick_count, [self.envs[b].scene for b in self.alive])
        t = _Tick(*self._read_states())
        potential = self.potential
        # Touch updates of the GP (one call; each row takes only its own contacts).
        if cfg.shape_source in TOUCH_SOURCES:
            potential = self._touch_update(potential, t.readings, self.alive)
        elif cfg.shape_source == "camera" and cfg.max_attempts > 1:
            # A camera-only estimate takes the contacts only at a regrasp.
            for i, rows in enumerate(self._collect_touches(t.readings, self.alive)):
                self.envs[self.alive[i]].pending.extend(rows)
        self._control(t, potential)
        for i in running:
            self._row_tick(t, i, potential)
        potential = self._moves(t, potential)
        self._actuate(t.actuate)
        self.potential = potential
        self._record_tick(t, running)
        dt = time.perf_counter() - t0
        self.tick_wall.append(dt)
        self.tick_count += 1
        for i in running:
            env = self.envs[self.alive[i]]
            env.wall += dt
            env.tick += 1
            if env.phase == DONE:
                self._close(self.alive[i])

    def _read_states(self):
        """Joints `(B, Q)`, pad readings and object positions `(B, 3)` of the running rows.

        A row whose simulator fails, or whose state is NaN or off the table, ends here (its
        reading is None; its joints stay the last command, so batched calls stay finite). The
        joints go to the device in one copy; the readings stay on the CPU (the phase logic
        reads them there; their contacts go to the GP in one batched copy).
        """
        cfg = self.config
        n = len(self.alive)
        q_meas = self.q_cmd.clone()
        measured: dict[int, torch.Tensor] = {}
        readings = [None] * n
        pos_now = np.zeros((n, 3))
        for i, b in enumerate(self.alive):
            env = self.envs[b]
            if env.phase == DONE:
                continue
            try:
                q_i = env.scene.joint_positions()
                readings[i] = read_tactile(env.scene) if env.felt is None else env.felt
                env.felt = None
                pos, _ = env.scene.object_pose()
                pos_now[i] = pos
                if not (torch.isfinite(q_i).all() and np.isfinite(pos).all()):
                    env.fail("NaN in the simulated state")
                elif not on_table(pos, cfg.scene.table_height):
                    lifted = env.phase in (LIFT, HOLD)
                    env.fail(
                        "object dropped and fell off the table"
                        if lifted
                        else "object thrown off the table"
                    )
                else:
                    measured[i] = q_i
            except pb.error as exc:
                env.fail(f"lost connection to the simulator: {exc}")
            except Exception as exc:  # noqa: BLE001 - one bad world must not end the batch
                env.fail(f"simulator error: {type(exc).__name__}: {exc}")
            if env.phase == DONE:
                readings[i] = None
        if measured:
            q_meas[list(measured)] = torch.stack(list(measured.values())).to(q_meas.device)
        return q_meas, readings, pos_now

    def _control(self, t: _Tick, potential) -> None:
        """One batched controller call for the rows that reach.

        The closing, lift and hold phases do not use it; a row's velocity and damping carry
        over to its own next step (so no row's state depends on its batch mates).
        """
        rows = [i for i, b in enumerate(self.alive) if self.envs[b].phase in (REACH, GUARD)]
        if not rows:
            return
        extra = {}
        if self.config.uses_grasp_sites and bool((self.site_scale[rows] > 0).any()):
            # The guarded move's shrinking standoff moves the sites inward with it (rows
            # without sites get precision 0: their rows add exact zeros).
            shift = (self.base_offsets - self.offsets)[rows, None, None]
            extra = {"sites": self.sites[rows] - shift * self.site_out[rows],
                     "site_scale": self.site_scale[rows]}  # fmt: skip
        if self.config.tip_variance and self.config.shape_source != "parametric":
            # uncertainty-aware tips: their pull falls with the posterior variance there
            extra["tip_scale"] = self._tip_scale(potential, t.q_meas[rows], rows)
        res = self.controller.step(self._drive(potential, rows), t.q_meas[rows],
                                   self.velocity[rows], approach=self.approach[rows],
                                   damping_scale=self.damping[rows], **extra)  # fmt: skip
        self.velocity[rows] = res.dq
        self.damping[rows] = res.damping_scale
        n = len(self.alive)
        q, dq = self.q_cmd.clone(), torch.zeros_like(self.q_cmd)
        q[rows], dq[rows] = res.q, res.dq
        tip = res.tip_distance.new_zeros((n, *res.tip_distance.shape[1:]))
        tip[rows] = res.tip_distance
        t.res, t.reached = SimpleNamespace(q=q, dq=dq, tip_distance=tip), rows
        # which rows arrived on the estimate: read by the phase logic, one copy to the host
        arrived = (tip.flatten(1).abs().amax(1) < self.config.converge_tip) & (
            dq.abs().amax(1) < self.config.converge_rest
        )
        t.arrived = arrived.tolist()
        for k, c in res.costs.items():
            t.costs[k] = torch.full((n,), math.nan, dtype=c.dtype, device=c.device)
            t.costs[k][rows] = c
        # the axis-guarded rows' stop at the table, for all of them in one call
        guarded = [i for i in rows if self.envs[self.alive[i]].phase == GUARD
                   and self.envs[self.alive[i]].guard is not None]  # fmt: skip
        if guarded:
            t.at_table = [False] * n
            for i, stop in zip(guarded, self._tips_at_table(q[guarded]).tolist(), strict=True):
                t.at_table[i] = stop

    def _tip_scale(self, potential, q: torch.Tensor, rows: list[int]) -> torch.Tensor:
        """``tip_variance``: the tips' precision factors `(R, 3)` of ``rows`` at joints ``q``.

        ``1 / (1 + var_d / s0^2)`` with ``var_d`` the posterior variance of the (undriven)
        estimate at each fingertip over its slope squared (m^2) and ``s0`` =
        ``tip_variance_scale``: one forward kinematics and one variance call for the rows.
        """
        with torch.no_grad():
            tips = self.robot.forward(q, jacobian=False).pos[:, self.tip_index]  # (R, 3, 3)
            var = potential.take(rows).variance(tips) / self.slopes[rows, None].square()
        return 1.0 / (1.0 + var / self.config.tip_variance_scale**2)

    def _row_tick(self, t: _Tick, i: int, potential) -> None:
        """Row ``i``'s phase logic for this tick (it adds the row to the tick's batched moves)."""
        cfg, q_cmd, lo, hi = self.config, self.q_cmd, self._lo, self._hi
        b = self.alive[i]
        env = self.envs[b]
        if env.phase == DONE:
            return
        rd = t.readings[i]
        if env.first_contact is None and int(rd.contacts[0]) > 0:
            env.first_contact = env.tick * cfg.control_dt
        fp = rd.finger_pressure()[0]
        passed = fp >= cfg.pressure_threshold
        env.ticks[PHASES[env.phase]] += 1
        if env.phase in (REACH, GUARD):
            q_cmd[i] = t.res.q[i]
            arrived = t.arrived[i]
            touched = float(rd.force[0].max()) >= cfg.contact_force
            if cfg.shape_source == "parametric":
                # The baseline may read the simulator: any link's force, object motion.
                moved = np.linalg.norm(t.pos_now[i] - env.object_ref) > cfg.moved_limit
                touched = touched or float(rd.hand_force[0]) >= cfg.contact_force or moved
            timeout = env.ticks["reach"] >= cfg.max_reach_ticks
            if touched:
                self._start_close(i, b, q_cmd, t.q_meas)
            elif env.phase == REACH and (arrived or timeout):
                if cfg.shape_source == "parametric":
                    self._start_close(i, b, q_cmd, t.q_meas)
                else:
                    # In the air (converged on the estimate, or out of reach time):
                    # keep going, guarded.
                    env.phase = GUARD
                    # The first guarded move closes the standoff (each tip towards
                    # the estimate: right when the tips surround the object); a
                    # retry moves the hand along its approach axis (right where the
                    # estimate is flat above a face and the first one stalled).
                    env.guard = (
                        None
                        if env.retries == 0
                        else (self._hand_points(t.q_meas[i]),
                              self._approach_axis(t.q_meas[i]), 0.0)
                    )  # fmt: skip
            elif env.phase == GUARD:
                if env.guard is None:
                    self.offsets[i] -= cfg.guard_step
                    ended = self.offsets[i] < -max(cfg.guard_margin, float(self.site_depth[i]))
                else:
                    start, axis, travel = env.guard
                    travel += cfg.guard_step
                    env.guard = (start, axis, travel)
                    ended = travel > cfg.guard_travel or t.at_table[i]
                if ended:
                    self.offsets[i] = self.base_offsets[i]
                    env.guard_misses += 1
                    if env.retries < cfg.guard_retries:
                        env.retries += 1
                        t.missed.append(i)
                        env.phase = REACH
                    else:
                        self._start_close(i, b, q_cmd, t.q_meas)
                elif env.guard is not None:
                    t.guarding.append(i)
        elif env.phase == EXPLORE:
            t.exploring.append(i)
        elif env.phase == CLOSE:
            for k, joints in enumerate(self.fingers):
                if bool(passed[k]) and k not in env.gripped:
                    # Keep squeezing: a position motor pushes only while its target
                    # leads, so the target stays grip_lead beyond the contact posture
                    # (the 5 N m force limit then sets the grip force).
                    env.gripped.add(k)
                    q_cmd[i, joints[0]] = t.q_meas[i, joints[0]] + cfg.grip_lead
                if not bool(passed[k]) and k not in env.gripped:
                    for j, rate in zip(joints, (1.0, cfg.distal_ratio), strict=True):
                        q_cmd[i, j] = torch.clamp(
                            q_cmd[i, j] + rate * cfg.close_rate,
                            t.q_meas[i, j] - cfg.max_lead,
                            t.q_meas[i, j] + cfg.max_lead,
                        )
            q_cmd[i] = torch.minimum(torch.maximum(q_cmd[i], lo), hi)
            # A finger that is stopped (its target leads by the full max_lead, or it
            # is at its limit) without pad pressure is blocked by a link contact.
            prox = self._prox
            lead = q_cmd[i, prox] - t.q_meas[i, prox]
            blocked = (lead >= cfg.blocked_lead * cfg.max_lead) | (
                q_cmd[i, prox] >= hi[prox] - 1e-6
            )
            blocked = blocked.cpu()  # beside the pads' ``passed``, on the host
            gripped = torch.tensor([k in env.gripped for k in range(3)], device="cpu")
            settled = passed | blocked | gripped
            timeout = env.ticks["close"] >= cfg.max_close_ticks
            if bool(settled.all()) or timeout:
                env.closing_timed_out = not bool(passed.any())
                why = self._closing_failed(env, rd, passed, potential, i)
                if why is not None and env.attempt < env.attempts_allowed(cfg):
                    t.regrasp.append((i, why))
                    t.actuate.append(i)
                    return
                env.phase = LIFT
                env.lift_start = (self._hand_points(q_cmd[i]), _object_in_palm(env.scene))
                env.grasp = rd
                self._record_grasp(env, i, potential, rd)
                env.true_friction = self._true_friction(env.scene)
                self._frame(b, "grasp")
        elif env.phase in (LIFT, HOLD) and self._lost_grasp(env, rd):
            t.regrasp.append((i, f"lost the object during the {PHASES[env.phase]}"))
        elif env.phase == RETREAT and env.set_down is not None:
            _, drop, n = env.set_down
            s = min(1.0, env.ticks["retreat"] / n)
            t.lowering.append((i, -drop * 0.5 * (1 - math.cos(math.pi * s))))
        elif env.phase == RETREAT:
            k = env.ticks["retreat"] - env.retreat_tick0
            s = min(1.0, k / self._retreat_ticks)
            t.retreating.append((i, 0.5 * (1 - math.cos(math.pi * s))))
            if k >= self._retreat_ticks:
                t.restarted.append(i)
        elif env.phase == LIFT:
            s = min(1.0, env.ticks["lift"] / self._lift_ticks)
            t.lifting.append((i, cfg.lift_height * 0.5 * (1 - math.cos(math.pi * s))))
            if env.ticks["lift"] >= self._lift_ticks:
                env.phase = HOLD
        elif env.phase == HOLD and env.ticks["hold"] >= self._hold_ticks:
            self._finish(env)
            self._frame(b, "hold")
            return
        t.actuate.append(i)

    def _moves(self, t: _Tick, potential):
        """The tick's batched moves: guarded moves, touches, regrasps, retreats, lifts."""
        alive, q_cmd, q_meas = self.alive, self.q_cmd, t.q_meas
        if t.missed:
            potential = self._miss_update(potential, t.missed, q_meas)
        if t.guarding:
            envs = [self.envs[alive[i]] for i in t.guarding]
            start = torch.stack([e.guard[0] for e in envs])
            shift = torch.stack([e.guard[1] * e.guard[2] for e in envs])
            q_cmd[t.guarding] = self._shift_ik(start, q_meas[t.guarding], shift)
        if t.exploring:
            potential, ended = self._explore_tick(potential, t.exploring, alive, q_cmd,
                                                  q_meas, t.readings)  # fmt: skip
            self.velocity[ended] = 0.0  # the reach starts from rest
        if t.regrasp:
            potential = self._begin_regrasp(potential, t.regrasp, alive, q_cmd, q_meas)
        if t.lowering:
            self._set_down_ik(t.lowering, alive, q_cmd)
        if t.retreating:
            self._retreat_ik(t.retreating, alive, q_cmd)
        for i in t.restarted:
            potential = self._restart(alive[i], i, potential)
            self.velocity[i] = 0.0
        if t.lifting:
            rows = [i for i, _ in t.lifting]
            start = torch.stack([self.envs[alive[i]].lift_start[0] for i in rows])
            dz = torch.tensor([h for _, h in t.lifting], dtype=q_cmd.dtype, device=q_cmd.device)
            q_cmd[rows] = self._lift_ik(start, q_cmd[rows], dz)
        return potential

    def _actuate(self, rows: list[int]) -> None:
        """Send the rows' joint targets and advance their worlds by ``control_dt``."""
        if not rows:
            return
        # One copy to PyBullet's side and one coupling map for every row (the scenes share
        # self.robot).
        angles = self.robot.to_urdf(self.q_cmd[rows].cpu().to(torch.float64)).tolist()
        for i, theta in zip(rows, angles, strict=True):
            env = self.envs[self.alive[i]]
            try:
                if env.phase == EXPLORE and self.config.explore_sample:
                    self._step_sampled(env, theta)
                else:
                    env.scene.command_urdf(theta)
                    env.scene.step(self._substeps)
                env.sent = theta
            except pb.error as exc:
                env.fail(f"lost connection to the simulator: {exc}")
            except Exception as exc:  # noqa: BLE001 - one bad world must not end the batch
                env.fail(f"simulator error: {type(exc).__name__}: {exc}")

    def _step_sampled(self, env: _Env, theta: list[float]) -> None:
        """``control_dt`` of an exploring world towards URDF joint targets ``theta`` `(15,)`.

        The targets go from the last ones sent to ``theta`` in equal parts, one per physics
        step, and the pads are read after each step. The first step whose pads feel
        ``contact_force`` holds the arm and hand where they are (the guarded move stops there,
        not a tick later) and becomes the tick's reading (``env.felt``); the rest of the tick
        steps on at that hold.
        """
        scene, force, n = env.scene, self.config.contact_force, self._substeps
        start = np.asarray(env.sent if env.sent is not None else theta)
        step = (np.asarray(theta) - start) / n
        for k in range(n):
            if env.felt is None:
                scene.command_urdf((start + (k + 1) * step).tolist())
            scene.step(1)
            if env.felt is not None:
                continue
            hand = pb.getContactPoints(scene.robot_id, scene.object_id,
                                       physicsClientId=scene.client)  # fmt: skip
            if not hand:
                continue  # no contact at all (the cheap test)
            rd = read_tactile(scene, hand=hand)
            if float(rd.force[0].max()) >= force:
                env.felt = rd
                scene.command(scene.joint_positions())

    def _record_tick(self, t: _Tick, rows: list[int]) -> None:
        """The trajectory of the rows that ran this tick (``record_trajectory``)."""
        if not self.config.record_trajectory or not rows:
            return
        q = t.q_meas[rows]
        tips = self.robot.forward(q, jacobian=False).pos[:, self.tip_index]
        tip_f = self.potential.take(rows).mean(tips).detach().cpu().numpy()
        q = q.cpu()
        names = list(t.costs)  # every cost in one copy to the host
        host = torch.stack([t.costs[k] for k in names]).cpu() if names else []
        costs = dict(zip(names, host, strict=True))
        for k, i in enumerate(rows):
            b = self.alive[i]
            tr, rd = self.envs[b].traj, t.readings[i]
            tr["q"].append(q[k].numpy().copy())
            tr["phase"].append(self.envs[b].phase)
            tr["pressure"].append(rd.pressure[0].numpy() if rd is not None else np.full(6, np.nan))
            tr["tip_f"].append(tip_f[k])
            tr["object"].append(self._object_pos(b))
            tr["costs"].append({key: float(c[i]) for key, c in costs.items()})

    # ---------------------------------------------------------------------------- helpers
    def _object_pos(self, b: int) -> np.ndarray:
        env = self.envs[b]
        if env.scene is None or env.reason is not None:
            return np.full(3, np.nan)
        try:
            return env.scene.object_pose()[0]
        except pb.error:
            return np.full(3, np.nan)

    def _frame(self, b: int, label: str) -> None:
        if b == 0 and self.config.record_frames and self.envs[0].reason is None:
            try:
                self.frames.append((label, render(self.envs[0].scene, self.config.camera)))
            except pb.error:
                pass

    def _start_close(self, i: int, b: int, q_cmd: torch.Tensor, q_meas: torch.Tensor) -> None:
        self.envs[b].phase = CLOSE
        q_cmd[i] = q_meas[i]
        self._record(self.envs[b], "q_close", q_meas[i])
        self._frame(b, "contact")

    def _gp_kwargs(self, points, normals, mask, point_std, normal_std, values=None):
        """Observation keywords for ``Posterior.update`` with each member's own slope.

        Isotropic location noise ``point_std`` enters as value noise ``(c point_std)^2``, the
        normal noise as gradient noise ``(c normal_std)^2 I`` (``c`` the member's slope).
        """
        c = self.slopes[:, None]
        kw = {
            "point_noise": (c * point_std).square() + 1e-6,
            "normal_noise": (c * normal_std).square(),
            "mask": mask,
            "normal_scale": self.slopes,
        }
        if values is not None:
            kw["values"] = values
        if normals is None:
            kw.pop("normal_noise")
        return points, normals, kw

    def _touch_update(self, potential, readings, alive):
        """Pad-model contacts (:mod:`torch_gpis.sim.tactile`) as one batched GP update."""
        return self._rows_update(potential, self._collect_touches(readings, alive), alive)

    def _collect_touches(self, readings, alive) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """New pad-model contacts ``(point, normal)`` per row (``touch_spacing`` apart)."""
        cfg = self.config
        new: list[list[tuple[np.ndarray, np.ndarray]]] = []
        for i, b in enumerate(alive):
            env, rd, rows = self.envs[b], readings[i], []
            if rd is not None and env.phase in (REACH, GUARD, CLOSE, EXPLORE):
                for k in range(rd.mask.shape[1]):
                    if not bool(rd.mask[0, k]):
                        continue
                    p = rd.points[0, k].numpy()
                    last = env.last_touch.get(k)
                    if last is None or np.linalg.norm(p - last) > cfg.touch_spacing:
                        env.last_touch[k] = p
                        rows.append((p, rd.normals[0, k].numpy()))
                        self._record_touch(env, i, k, p, rows[-1][1])
            new.append(rows)
        return new

    def _rows_update(self, potential, new, alive):
        """Contacts ``(point, normal)`` per row `(B,)` as one batched pad-model GP update."""
        for i, b in enumerate(alive):
            self.envs[b].touches += len(new[i])
        kmax = max(len(r) for r in new)
        if kmax == 0:
            return potential
        pts = torch.zeros(len(alive), kmax, 3, dtype=torch.float64, device="cpu")
        nrm = torch.zeros_like(pts)
        nrm[..., 2] = 1.0
        mask = torch.zeros(len(alive), kmax, dtype=torch.bool, device="cpu")
        for i, rows in enumerate(new):
            for k, (p, nv) in enumerate(rows):
                pts[i, k], nrm[i, k], mask[i, k] = torch.from_numpy(p), torch.from_numpy(nv), True
        pts, nrm, mask = (v.to(self.device) for v in (pts, nrm, mask))  # gathered on the host
        p, nv, kw = self._gp_kwargs(pts, nrm, mask, PAD_POINT_STD, PAD_NORMAL_STD)
        return potential.update(p, nv, **kw)

    def _miss_update(self, potential, rows: list[int], q: torch.Tensor):
        """A guarded move that found nothing: the fingertips' positions are free space."""
        pos = self.robot.forward(q, jacobian=False).pos[:, self.tip_index]  # (B, 3, 3)
        mask = torch.zeros(pos.shape[:2], dtype=torch.bool, device=pos.device)
        mask[rows] = True
        values = (self.slopes * self.config.free_value)[:, None].expand(mask.shape)
        obs = free_space(pos.reshape(-1, 3), values.reshape(-1))
        noise = obs.point_noise.reshape(mask.shape)
        p, _, kw = self._gp_kwargs(pos, None, mask, 0.0, 0.0, values=values.clone())
        kw["point_noise"] = noise
        self._record_misses(rows, pos, values, noise)
        return potential.update(p, None, **kw)

    # ----------------------------------------------------------------------------- explore
    def _start_explore(self, rows: list[int], q_cmd: torch.Tensor) -> None:
        """The episodes of ``rows`` explore first, the hand in ``explore_hand``."""
        cfg = self.config
        q_cmd[rows, 7:] = torch.tensor(cfg.explore_hand, dtype=q_cmd.dtype, device=q_cmd.device)
        for i in rows:
            env = self.envs[self.alive[i]]
            env.phase, env.touches_left = EXPLORE, cfg.touches
            env.explore = {"targets": [], "normals": [], "scores": [], "contacts": [],
                           "touches": 0, "ticks": []}  # fmt: skip
            env.touch_gen = torch.Generator().manual_seed(self.seeds[self.alive[i]] + 104729)

    def _explore_tip(self) -> int:
        """Hand-point index of the exploring finger's tip."""
        return self.robot.index(f"{self.config.explore_finger}_tip")[0]

    def _can_touch(self, i: int, member) -> bool:
        """Whether row ``i``'s first look leaves any target the exploring pad faces.

        Any reachable candidate the pad faces counts, whatever the policy (no generator
        draws), with the hand in ``explore_hand`` at the start pose. Without one, the episode
        does not explore.
        """
        from torch_gpis.control.touch_targets import touch_targets

        cfg, r = self.config, slice(i, i + 1)
        q = self.q_cmd[r].clone()
        q[:, 7:] = torch.tensor(cfg.explore_hand, dtype=q.dtype, device=q.device)
        pad = self.robot.forward(q, jacobian=False).z[:, self._explore_tip()]
        before = cfg.explore_pad_filter == "before"
        tt = touch_targets(member, self.robot, q, self.centers[r], self.radii[r],
                           k=1 if before else 256, slope=self.slopes[r],
                           table_height=cfg.scene.table_height, approach=cfg.explore_approach,
                           table_clearance=cfg.explore_clearance,
                           facing=pad if before else None, facing_cos=FACING_COS)  # fmt: skip
        return bool(_faced(tt, 0, pad[0]).any())

    def _next_touches(self, potential, rows: list[int], alive, q_meas, q_cmd):
        """New touch targets for ``rows`` (one batched call), or the end of their exploring.

        Returns the potential (a row that ends may take a fresh look, :meth:`_end_explore`).
        """
        from torch_gpis.control.touch_targets import touch_targets

        cfg = self.config
        done = [self.envs[b].explore["targets"] for b in alive]
        opts = {"dtype": q_meas.dtype, "device": q_meas.device}
        exclude = torch.zeros(len(alive), max(1, max(map(len, done))), 3, **opts)
        for i, pts in enumerate(done):
            if pts:
                exclude[i, : len(pts)] = torch.tensor(pts, **opts)
            exclude[i, len(pts) :] = math.inf  # padding: far from every candidate
        # only the rows that choose now draw (a row's draws do not depend on its batch mates)
        gens = [self.envs[b].touch_gen if i in rows else None for i, b in enumerate(alive)]
        tip = self._explore_tip()
        kin = self.robot.forward(q_meas, jacobian=False)
        facing = kin.z[:, tip].clone()  # rows that do not choose now: ignored
        for i in rows:
            env = self.envs[alive[i]]
            if env.explore_frame is None:
                # The hand keeps this orientation while it explores (the lift's IK moves it):
                # its hand points, the touching tip and that tip's pad normal.
                env.explore_frame = (self._hand_points(q_meas[i]), kin.pos[i, tip].clone(),
                                     kin.z[i, tip].clone())  # fmt: skip
            facing[i] = env.explore_frame[2]
        before = cfg.explore_pad_filter == "before"  # only targets the pad faces compete
        tt = touch_targets(potential, self.robot, q_meas, self.centers, self.radii,
                           k=cfg.explore_choices, slope=self.slopes,
                           table_height=cfg.scene.table_height, approach=cfg.explore_approach,
                           exclude=exclude, table_clearance=cfg.explore_clearance,
                           policy=cfg.touch_policy, generator=gens, point_std=PAD_POINT_STD,
                           facing=facing if before else None,
                           facing_cos=FACING_COS)  # fmt: skip
        for i in rows:
            env = self.envs[alive[i]]
            faces = _faced(tt, i, facing[i])  # the first is the best ("before": all face)
            if env.touches_left == 0 or not bool(faces.any()):
                potential = self._return_from_explore(potential, i, env, q_cmd, kin.pos[i, tip])
                continue
            j = int(torch.nonzero(faces)[0, 0])
            env.touches_left -= 1
            p, n = tt.points[i, j], tt.normals[i, j]
            start = p + cfg.explore_approach * n
            # Up over the estimate's top, over the start, down to it: never through it.
            safe = float(self.centers[i, 2] + self.radii[i]) + cfg.explore_lift
            safe = max(safe, float(start[2]))
            now = kin.pos[i, tip].clone()
            up = now.clone()
            up[2] = max(safe, float(up[2]))
            over = start.clone()
            over[2] = safe
            env.touch = {"p": p, "n": n, "cmd": now, "way": [up, over, start],
                         "stage": "transit", "ticks": 0, "back": start}  # fmt: skip
            rec = env.explore
            rec["targets"].append(p.tolist())
            rec["normals"].append(n.tolist())
            rec["scores"].append(float(tt.scores[i, j]))
            rec["contacts"].append(False)
            rec["ticks"].append(env.phase_ticks)
        return potential

    def _return_from_explore(
        self, potential, i: int, env: _Env, q_cmd: torch.Tensor, tip: torch.Tensor
    ):
        """Row ``i`` has touched enough: the hand opens and goes back to where exploring began.

        That is the start pose over the object, reached up over the estimate's top and across
        (a touch's transit), so the reach comes from above with an open hand, as without
        exploring. With ``explore_return`` off the reach starts where the hand is.
        """
        cfg = self.config
        if not cfg.explore_return:
            return self._end_explore(potential, i, env, q_cmd)
        q_cmd[i, 7:] = self.robot.home(like=q_cmd)[7:]
        home = env.explore_frame[1]
        safe = max(float(self.centers[i, 2] + self.radii[i]) + cfg.explore_lift, float(home[2]))
        up, over = tip.clone(), home.clone()
        up[2] = max(safe, float(up[2]))
        over[2] = safe
        way = [up, over, home] if env.explore["targets"] else []
        env.touch = {"cmd": tip.clone(), "way": way, "stage": "return", "ticks": 0}
        return potential

    def _end_explore(self, potential, i: int, env: _Env, q_cmd: torch.Tensor):
        """Row ``i`` reaches next; returns the potential.

        With ``explore_relook`` (and ``relook``) and at least one touch made, the camera looks
        again: a touch can push the object (see ``explore_relook``), and when the fresh look's
        centre is more than ``relook_moved`` from the estimate's, the row takes the fresh
        camera estimate (the touches describe a pose the object left).
        """
        env.phase, env.touch = REACH, None
        rec = env.explore
        rec["touches"] = env.touches
        rec["end_tick"] = env.phase_ticks
        if rec["targets"]:  # what the touches taught: the variance at the targets now
            opts = {"dtype": q_cmd.dtype, "device": q_cmd.device}
            x = torch.zeros(len(self.slopes), len(rec["targets"]), 3, **opts)
            x[i] = torch.tensor(rec["targets"], **opts)
            var = potential.variance(x)[i] / self.slopes[i].square()
            rec["scores_after"] = var.tolist()
        q_cmd[i, 7:] = self.robot.home(like=q_cmd)[7:]
        b, moved, replaced = self.alive[i], None, False
        cfg = self.config
        if rec["targets"] and cfg.explore_relook and cfg.relooks and cfg.relook_moved is not None:
            found = self._look_again(b, i, seed=self.seeds[b] + 3571)
            if found is not None:
                moved = float((found.center.to(self.centers[i]) - self.centers[i]).norm())
                replaced = moved > cfg.relook_moved
                if replaced:
                    potential = potential.replaced(i, self._potential(i, found))
                    self._record_camera(b, found, relook=True)
        rec["moved"], rec["replaced"] = moved, replaced
        self._choose_sites(i, self._drive(potential, [i]), q_cmd[i])
        return potential

    def _explore_tick(self, potential, rows, alive, q_cmd, q_meas, readings):
        """One tick of the touches of ``rows``: targets, guarded moves, one batched IK.

        Returns the potential (misses added as free space) and the rows that end exploring.
        """
        cfg = self.config
        # A new touch starts once the hand has settled into ``explore_hand`` (its joints move
        # the fingertip the arm's IK positions), or after ``explore_ticks`` of waiting: a
        # finger the object blocks never settles, and the episode would wait for ever.
        settled = (q_meas[:, 7:] - q_cmd[:, 7:]).abs().amax(-1) < 0.05
        need = []
        for i in rows:
            env = self.envs[alive[i]]
            if env.touch is None:
                env.explore_wait += 1
                if bool(settled[i]) or env.explore_wait > cfg.explore_ticks:
                    need.append(i)
                    env.explore_wait = 0
        if need:
            potential = self._next_touches(potential, need, alive, q_meas, q_cmd)
        tip = self._explore_tip()
        tips = self.robot.forward(q_meas, jacobian=False).pos[:, tip]
        # Where the last arm command puts the tip with the hand as measured (the hand's own
        # joints move the tip while they settle into ``explore_hand``).
        told = torch.cat([q_cmd[:, :7], q_meas[:, 7:]], 1)
        told = self.robot.forward(told, jacobian=False).pos[:, tip]
        moving, starts, shifts, misses = [], [], [], []
        for i in rows:
            env = self.envs[alive[i]]
            t = env.touch
            if t is None:
                continue
            t["ticks"] += 1
            pressed = float(readings[i].force[0].max()) >= cfg.contact_force
            # The tip lags its command: something the pads do not feel blocks the hand.
            speed = cfg.guard_step if t["stage"] == "approach" else cfg.explore_speed
            lag = float((tips[i] - told[i]).norm()) > cfg.explore_lag + speed
            if t["stage"] == "return":
                open_ = bool(settled[i]) or t["ticks"] >= 2 * cfg.explore_ticks
                if not t["way"] and open_:  # back and open: the reach starts
                    potential = self._end_explore(potential, i, env, q_cmd)
                    continue
                # A contact or a blocked hand on the way back ends the return there.
                if pressed or (lag and t["ticks"] > 1) or t["ticks"] >= cfg.explore_ticks:
                    t["cmd"], t["way"] = tips[i].clone(), []
                elif t["way"] and _towards(t, t["way"][0], cfg.explore_speed):
                    t["way"].pop(0)
            elif t["stage"] == "transit":
                if pressed or (lag and t["ticks"] > 1):
                    # Stopped on the way (a pad contact is a touch too): back off upwards.
                    env.explore["contacts"][-1] = pressed
                    t["stage"], t["back"] = "retract", tips[i] + t["n"].new_tensor([0, 0, 0.03])
                    t["cmd"] = tips[i].clone()
                elif _towards(t, t["way"][0], cfg.explore_speed):
                    t["way"].pop(0)
                    if not t["way"]:
                        t["stage"] = "approach"
            elif t["stage"] == "approach":
                if pressed or lag:
                    env.explore["contacts"][-1] = pressed
                    t["stage"], t["cmd"] = "retract", tips[i].clone()
                else:
                    t["cmd"] = t["cmd"] - cfg.guard_step * t["n"]
                    if float((t["cmd"] - t["p"]) @ t["n"]) < -cfg.guard_margin:
                        misses.append(i)
                        t["stage"] = "retract"
            elif _towards(t, t["back"], cfg.explore_speed):
                env.touch = None  # backed off: the next target
            if env.touch is not None and t["stage"] != "return" and t["ticks"] >= cfg.explore_ticks:
                t["stage"] = "retract"
            moving.append(i)
            frame = env.explore_frame
            starts.append(frame[0])
            shifts.append(t["cmd"] - frame[1])
        if misses:
            potential = self._free_update(potential, misses, tips)
        if moving:
            # The hand translates without turning: the lift's IK on its three points.
            q_cmd[moving] = self._shift_ik(torch.stack(starts), q_cmd[moving],
                                           torch.stack(shifts))  # fmt: skip
        ended = [i for i in rows if self.envs[alive[i]].phase != EXPLORE]
        return potential, ended

    def _free_update(self, potential, rows: list[int], points: torch.Tensor):
        """Free space at ``points`` `(B, 3)` of ``rows`` (a touch that found nothing)."""
        pos = points[:, None]
        mask = torch.zeros(pos.shape[:2], dtype=torch.bool, device=pos.device)
        mask[rows] = True
        values = (self.slopes * self.config.free_value)[:, None]
        obs = free_space(pos.reshape(-1, 3), values.reshape(-1))
        p, _, kw = self._gp_kwargs(pos, None, mask, 0.0, 0.0, values=values.clone())
        kw["point_noise"] = obs.point_noise.reshape(mask.shape)
        self._record_misses(rows, pos, values, kw["point_noise"])
        return potential.update(p, None, **kw)

    # ----------------------------------------------------------------------------- regrasp
    def _sensed_epsilon(self, reading: TactileReading) -> float:
        """Ferrari-Canny epsilon of one hand's pad-model contacts (0 without force closure)."""
        cfg = self.config
        pts, nrm, mask = grasp_contacts(reading)
        eps = float(epsilon_quality(pts, nrm, cfg.grasp_friction, edges=cfg.quality_edges,
                                    mask=mask)[0])  # fmt: skip
        return eps if eps > CLOSURE_TOL else 0.0

    def _closing_failed(
        self, env: _Env, rd: TactileReading, passed: torch.Tensor, potential=None, i: int = 0
    ) -> str | None:
        """Record the end of a closing (row ``i``); why it failed (None when the hand may lift).

        Reads the pads only: no finger passed ``pressure_threshold``, or (``closure_check``)
        the sensed contacts are not in force closure, or (``scorer``) the learned scorer rates
        the grasp below its threshold (from the pads and the estimate ``potential``).
        """
        cfg = self.config
        mask = rd.mask[0]
        eps = self._sensed_epsilon(rd) if bool(mask.any()) else 0.0
        env.close_record = {
            "contacts": rd.points[0][mask].tolist(),
            "pressed": int(passed.sum()),
            "epsilon": eps,
        }
        env.lift_force0 = float(rd.force[0].sum())
        env.lift_fingers0 = int((rd.finger_pressure()[0] >= cfg.slip_pressure).sum())
        env.slip_count = 0
        why = None
        if not bool(passed.any()):
            why = "no finger pressed"
        elif cfg.closure_check and eps <= 0.0:
            why = "no force closure"
        if cfg.scorer is not None:  # every closing is scored (the attempt's record keeps it)
            scorer = load_grasp_scorer(cfg.scorer)
            score = float(scorer.score(self._scorer_inputs(rd, eps, potential, i))[0])
            env.close_record["score"] = score
            if why is None and score < scorer.threshold:
                why = f"low grasp score ({score:.2f})"
                if env.free_rejections < cfg.scorer_rejections:
                    env.free_rejections += 1
        return why

    def _scorer_inputs(self, rd: TactileReading, eps: float, potential, i: int) -> dict:
        """The inputs of :func:`~torch_gpis.control.grasp_scorer.grasp_features` for row ``i``.

        What the episode knows at the end of a closing, as ``record_data`` stores it at the
        lift (float32): the features of a recorded lift equal those computed here.
        """
        member = potential.members[i]  # row i's own GP (batch (1,))
        x = rd.points[0][None].to(self.device)
        with torch.no_grad():
            f, g = member.mean_and_grad(x)
            var = member.variance(x)
        # the scorer's inputs on the host, with the pad reading (the scorer runs on the CPU)
        f, g, var = f[0].cpu(), g[0].cpu(), var[0].cpu()
        off = ~rd.mask[0]
        nan = torch.tensor(math.nan, dtype=f.dtype, device="cpu")
        k = member.kernel
        hyper = [k.length_scale.reshape(-1)[0], k.variance.reshape(-1)[0], self.slopes[i]]
        hyper = [h.cpu() for h in hyper]
        env = self.envs[self._alive[i]]
        out = {
            "lift_mask": rd.mask[0], "lift_points": rd.points[0], "lift_normals": rd.normals[0],
            "lift_force": rd.force[0], "lift_pressure": rd.pressure[0],
            "lift_f": torch.where(off, nan, f), "lift_var": torch.where(off, nan, var),
            "lift_grad": torch.where(off[:, None], nan, g), "gp_hyper": torch.stack(hyper),
            "gp_center": self.centers[i].cpu(), "gp_radius": self.radii[i].cpu(),
            "epsilon": torch.tensor(eps, device="cpu"),
            "touch_observations": torch.tensor(env.touches, device="cpu"),
        }  # fmt: skip
        return {key: v.detach().float()[None] if key != "lift_mask" else v[None]
                for key, v in out.items()}  # fmt: skip

    def _lost_grasp(self, env: _Env, rd: TactileReading) -> bool:
        """Lift or hold: the pads lost the object (and an attempt is left to retry).

        From the pad readings only (a robot does not see the object's pose in its hand): the
        summed pad force fell below ``slip_fraction`` of the force at the start of the lift,
        or fewer fingers press than ``min(2, pressing then)``, ``slip_ticks`` ticks in a row.
        """
        cfg = self.config
        if env.attempt >= env.attempts_allowed(cfg):
            return False
        force = float(rd.force[0].sum())
        pressing = int((rd.finger_pressure()[0] >= cfg.slip_pressure).sum())
        lost = force < cfg.slip_fraction * env.lift_force0 or pressing < min(2, env.lift_fingers0)
        env.slip_count = env.slip_count + 1 if lost else 0
        return env.slip_count >= cfg.slip_ticks

    def _attempt_record(self, env: _Env, reason: str | None) -> dict:
        """The JSON-ready record of the current attempt (see :attr:`Outcome.attempts`)."""
        rec = {"attempt": env.attempt, "reason": reason, "touches": env.touches - env.touches0}
        rec.update({"contacts": [], "pressed": 0, "epsilon": None, "sites": env.sites})
        rec["set_down"] = env.set_down_drop
        rec.update(env.close_record)
        rec["ticks"] = dict(env.ticks)
        return rec

    def _begin_regrasp(self, potential, rows: list[tuple[int, str]], alive, q_cmd, q_meas):
        """Give up the attempts of ``rows``: log them, add their contacts, open and back off.

        ``camera+touch`` has added its contacts online; a ``camera`` estimate takes the
        contacts of the failed attempt now (one batched update). A closing without a pressed
        finger adds its fingertips' end positions as free space. The hand then retreats
        ``retreat_distance`` (straight up; with ``retreat_up`` off, away from the approach
        point, the estimate's centre) while the fingers open to the start posture; with
        ``set_down``, a lift that lost the object first sets it down (:meth:`_set_down_drop`).
        """
        pending = [[] for _ in alive]
        for i, why in rows:
            env = self.envs[alive[i]]
            env.given_up = why  # logged when the retreat ends (with its ticks)
            pending[i], env.pending = env.pending, []
            env.phase = RETREAT
            env.retreat_tick0 = 0
            drop = self._set_down_drop(env, q_cmd[i], why)
            if drop > 0.0:
                # Grip held (the hand joints keep their targets); the retreat starts below.
                n = max(2, math.ceil(self._lift_ticks * drop / self.config.lift_height))
                env.set_down = (self._hand_points(q_cmd[i]), drop, n)
                env.set_down_drop = drop
            else:
                self._open_and_back_off(i, q_cmd, q_meas)
        if any(pending):
            potential = self._rows_update(potential, pending, alive)
        # A closing that pressed nothing swept free space: where its fingertips ended, the
        # estimate has no object (else the next attempt repeats the same miss).
        empty = [i for i, why in rows if why == "no finger pressed"]
        if empty and self.config.shape_source != "parametric":  # a fitted shape has no data
            potential = self._miss_update(potential, empty, q_meas)
        return potential

    def _set_down_drop(self, env: _Env, q: torch.Tensor, why: str) -> float:
        """How far (m) a hand that lost its object while lifting lowers it first (0: not at all).

        Only after a lift or hold that lost the object: the height the hand points rose since
        the lift started, at the commanded joints ``q`` `(Q,)` (what the robot knows), less
        ``set_down_margin``; below 5 mm it is not worth it. The pads cannot tell whether the
        object is still in the hand (it may hang on a finger's link, which has no pad), so
        the hand always goes down.
        """
        cfg = self.config
        if not cfg.set_down or env.lift_start is None or not why.startswith("lost the object"):
            return 0.0
        rose = float((self._hand_points(q)[:, 2] - env.lift_start[0][:, 2]).mean())
        drop = rose - cfg.set_down_margin
        return drop if drop >= 0.005 else 0.0

    def _open_and_back_off(self, i: int, q_cmd: torch.Tensor, q_meas: torch.Tensor) -> None:
        """Row ``i`` starts its retreat from where it is: arm held, fingers open to home."""
        env = self.envs[self.alive[i]]
        points = self._hand_points(q_meas[i])
        if self.config.retreat_up:
            away = torch.zeros_like(points[0])
            away[2] = 1.0
        else:
            away = points[0] - self.approach[i].to(points)
        env.retreat = (points, away / away.norm().clamp_min(1e-9))
        env.set_down = None
        env.retreat_tick0 = env.ticks["retreat"]
        hand = slice(7, None)
        q_cmd[i] = q_meas[i]
        q_cmd[i, hand] = self.robot.home(like=q_cmd)[hand]

    def _set_down_ik(self, rows: list[tuple[int, float]], alive, q_cmd):
        """Arm joints for the rows setting an object down ``(row, height)``: one batched IK.

        A row whose lowering is done, or whose fingertips come within ``guard_table`` of the
        table, opens and starts its retreat on the next tick.
        """
        idx = [i for i, _ in rows]
        envs = [self.envs[alive[i]] for i in idx]
        start = torch.stack([e.set_down[0] for e in envs])
        dz = torch.tensor([h for _, h in rows], dtype=q_cmd.dtype, device=q_cmd.device)
        q_cmd[idx] = self._lift_ik(start, q_cmd[idx], dz)
        low = self._tips_at_table(q_cmd[idx]).tolist()
        for i, e, at_table in zip(idx, envs, low, strict=True):
            if at_table or e.ticks["retreat"] >= e.set_down[2]:
                self._open_and_back_off(i, q_cmd, q_cmd)
        return q_cmd

    def _retreat_ik(self, rows: list[tuple[int, float]], alive, q_cmd):
        """Arm joints for the retreating rows ``(row, share done)``: one batched IK."""
        idx = [i for i, _ in rows]
        start = torch.stack([self.envs[alive[i]].retreat[0] for i in idx])
        shift = torch.stack([self.envs[alive[i]].retreat[1] * s for i, s in rows])
        q_cmd[idx] = self._shift_ik(start, q_cmd[idx], self.config.retreat_distance * shift)
        return q_cmd

    def _restart(self, b: int, i: int, potential):
        """The next attempt of environment ``b`` (row ``i``) reaches from where the hand is.

        After a lift that lost the object (it may have dropped, slid or tipped over, so the
        contacts describe a pose it left), the camera looks again (:meth:`_look_again`) and
        the row's estimate is the fresh camera estimate; ``parametric`` looks again after any
        failed attempt and fits its class to the fresh view. Returns the potential.
        """
        env, cfg = self.envs[b], self.config
        # After a lost lift the contacts describe a pose the object left, and a fitted shape
        # learns nothing from a failed closing (which may have pushed or tipped the object):
        # both take the fresh look. A GP source's failed closing keeps its refined estimate
        # (the contacts and free space it learned) unless the fresh look saw the object move.
        fresh = str(env.given_up).startswith("lost the object") or cfg.shape_source == "parametric"
        if cfg.relooks and (fresh or cfg.relook_moved is not None):
            found = self._look_again(b, i)
            if found is not None and not fresh:
                shift = float((found.center.to(self.centers[i]) - self.centers[i]).norm())
                found = found if shift > cfg.relook_moved else None
            if found is not None:
                potential = potential.replaced(i, self._potential(i, found))
                self._record_camera(b, found, relook=True)
        env.log.append(self._attempt_record(env, env.given_up))
        for k, v in env.ticks.items():
            env.ticks_done[k] += v
        env.ticks = {p: 0 for p in TICKED}
        env.attempt += 1
        env.touches0 = env.touches
        env.phase = REACH
        env.retries = 0
        env.gripped = set()
        env.last_touch = {}
        env.closing_timed_out = False
        env.lift_start = env.grasp = env.retreat = env.set_down = env.set_down_drop = None
        env.retreat_tick0 = 0
        env.close_record = {}
        env.slip_count = 0
        self.offsets[i] = self.base_offsets[i]
        self._choose_sites(i, self._drive(potential, [i]), self.q_cmd[i])
        return potential

    def _look_again(self, b: int, i: int, seed: int | None = None):
        """A fresh camera estimate of episode ``b`` (row ``i``), or None if perception fails.

        The arm moves out of the camera's view and back (the simulator sets its joints, as the
        first look does; no simulated time passes), the camera renders with a seed of its own
        per attempt (or ``seed``), and the estimate is built as at the start.
        """
        env, q = self.envs[b], self.q_cmd[i].cpu().clone()
        seed = self.seeds[b] + 7919 * env.attempt if seed is None else seed
        try:
            o, frame = self._observe_parked(b, seed)
            found = self._estimate(b, o, frame)
            if self.config.shape_source == "parametric":  # its motion check reads the pose
                env.object_ref = np.asarray(env.scene.object_pose()[0], dtype=np.float64)
        except (pb.error, InputDataError):
            found = None  # keep the refined estimate
        try:
            env.scene.place_robot(q)
        except pb.error as exc:
            env.fail(f"lost connection to the simulator: {exc}")
        return found

    _LIFT_POINTS = ("palm", "palm_corner_0", "palm_corner_1")

    def _hand_points(self, q: torch.Tensor) -> torch.Tensor:
        """World positions `(3, 3)` of the three hand points the lift keeps level, at ``q``."""
        return self.robot.forward(q[None], jacobian=False).pos[0, self._lift_index].clone()

    def _lift_ik(self, start: torch.Tensor, q: torch.Tensor, dz: torch.Tensor) -> torch.Tensor:
        """Arm joints `(k, Q)` that put the hand points `(k, 3, 3)` ``dz`` `(k,)` higher."""
        shift = torch.zeros(dz.shape[0], 3, dtype=q.dtype, device=q.device)
        shift[:, 2] = dz
        return self._shift_ik(start, q, shift)

    def _shift_ik(self, start: torch.Tensor, q: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """Arm joints `(k, Q)` that move the hand points `(k, 3, 3)` by ``shift`` `(k, 3)`.

        Damped least squares on the three points, batched over the ``k`` lifting worlds. A
        joint at its limit is held there and drops out of the next iteration's Jacobian, so
        the others make up for it (a lift from a low grasp runs the wrist into its limit; an
        unclamped target there is not followed and the hand swings sideways).
        """
        idx = self._lift_index
        lo, hi = (b[:7] for b in self.robot.limits(like=q))
        target = start + shift[:, None]
        q = q.clone()
        k = q.shape[0]
        damp = 1e-4 * torch.eye(3 * len(idx), dtype=q.dtype, device=q.device)
        free = torch.ones(k, 1, 7, dtype=q.dtype, device=q.device)
        for _ in range(self.config.lift_ik_iterations):
            kin = self.robot.forward(q)
            err = (target - kin.pos[:, idx]).reshape(k, -1, 1)
            # A world whose points are all within the tolerance stops there, as it would
            # alone (its outcome must not depend on its batch mates); a clamped joint leaves
            # a larger error and another iteration.
            moving = err.abs().amax((1, 2)) >= self.config.lift_ik_tolerance  # (k,)
            if not bool(moving.any()):
                break
            jac = kin.jac_pos[:, idx][..., :7].reshape(k, -1, 7) * free
            dq = _rows_mT(jac, torch.linalg.solve(_rows_gram(jac) + damp, err))
            dq = torch.where(moving[:, None, None], dq, torch.zeros_like(dq))
            arm = torch.minimum(torch.maximum(q[:, :7] + dq.squeeze(-1), lo), hi)
            q[:, :7] = arm
            free = ((arm > lo + 1e-4) & (arm < hi - 1e-4)).to(q.dtype)[:, None]
        return q

    def _approach_axis(self, q: torch.Tensor) -> torch.Tensor:
        """Unit vector `(3,)` from the palm to the fingertips' centroid at ``q`` `(Q,)`."""
        pos = self.robot.forward(q[None], jacobian=False).pos[0]
        axis = pos[self.tip_index].mean(0) - pos[self.robot.index("palm")[0]]
        return axis / axis.norm().clamp_min(1e-9)

    def _tips_at_table(self, q: torch.Tensor) -> torch.Tensor:
        """`(B,)` bool: a fingertip is within ``guard_table`` of the table at ``q`` `(B, Q)`."""
        z = self.robot.forward(q, jacobian=False).pos[:, self.tip_index, 2]
        return z.min(-1).values < self.config.scene.table_height + self.config.guard_table

    def _true_friction(self, scene: Scene) -> float:
        """PyBullet's pad-object friction: the product of the two lateral frictions."""
        obj = pb.getDynamicsInfo(scene.object_id, -1, physicsClientId=scene.client)[1]
        return float(obj) * self.config.scene.pad_friction

    def _grasp_quality(self, episodes: list[int]) -> dict[int, tuple[float, float]]:
        """``(epsilon, epsilon_true)`` per episode that lifted, from its grasp reading."""
        cfg = self.config
        lifted = [b for b in episodes if self.envs[b].grasp is not None]
        if not lifted:
            return {}
        reading = TactileReading.stack([self.envs[b].grasp for b in lifted])
        pts, nrm, mask = grasp_contacts(reading)
        sensed = epsilon_quality(pts, nrm, cfg.grasp_friction, edges=cfg.quality_edges, mask=mask)
        pts, nrm, mask = grasp_contacts(reading, exact=True)
        true = torch.zeros_like(sensed)
        mus = torch.tensor([self.envs[b].true_friction for b in lifted], dtype=torch.float64,
                           device="cpu")  # fmt: skip
        for mu in mus.unique().tolist():  # one call per friction (usually one in all)
            rows = mus == mu
            true[rows] = epsilon_quality(pts[rows], nrm[rows], mu, edges=cfg.quality_edges,
                                         mask=mask[rows])  # fmt: skip
        sensed = torch.where(sensed > CLOSURE_TOL, sensed, torch.zeros_like(sensed))
        true = torch.where(true > CLOSURE_TOL, true, torch.zeros_like(true))
        return {b: (float(sensed[k]), float(true[k])) for k, b in enumerate(lifted)}

    def _finish(self, env: _Env) -> None:
        cfg = self.config
        try:
            pos, _ = env.scene.object_pose()
            rise = float(pos[2] - env.object_z0)
            table = pb.getContactPoints(env.scene.object_id, env.scene.table_id,
                                        physicsClientId=env.scene.client)  # fmt: skip
            env.lifted = rise
            env.slip = float(np.linalg.norm(_object_in_palm(env.scene) - env.lift_start[1]))
            ok = rise >= cfg.success_fraction * cfg.lift_height and not table
            if not ok:
                env.reason = (
                    "object not lifted"
                    + ("; no finger passed the pressure threshold" if env.closing_timed_out else "")
                    + f" (rose {rise * 100:.1f} cm)"
                )
            env.success = ok
            env.final = read_tactile(env.scene)
            self._record(env, "q_hold", env.scene.joint_positions())
        except pb.error as exc:
            env.fail(f"lost connection to the simulator: {exc}")
            return
        env.phase = DONE

    def _close(self, b: int) -> None:
        """Episode ``b`` ended: its outcome (and arrays), its simulator closed, the callback."""
        cfg, env = self.config, self.envs[b]
        final = env.final
        eps, eps_true = self._grasp_quality([b]).get(b, (None, None))
        env.outcome = Outcome(
            success=env.success and env.reason is None,
            reason=env.reason,
            object=env.label[0],
            position=env.label[1],
            yaw=env.label[2],
            shape_source=cfg.shape_source,
            seed=self.seeds[b],
            final_pressure=final.pressure[0].tolist() if final is not None else [0.0] * 6,
            finger_pressure=(
                final.finger_pressure()[0].tolist() if final is not None else [0.0] * 3
            ),
            contact_count=int(final.contacts[0]) if final is not None else 0,
            slip=env.slip,
            lift=env.lifted,
            time_to_contact=env.first_contact,
            ticks={k: env.ticks_done[k] + v for k, v in env.ticks.items()},
            closing_timed_out=env.closing_timed_out,
            touch_observations=env.touches,
            wall_time=env.wall,
            epsilon=eps,
            epsilon_true=eps_true,
            force_closure=None if eps is None else eps > 0.0,
            attempts=[*env.log, self._attempt_record(env, env.reason)],
            explore=env.explore,
        )
        if cfg.record_data:
            env.arrays = self._episode_data(env)
        if env.scene is not None:
            env.scene.close()
        if self._on_outcome is not None:
            self._on_outcome(b, env.outcome, env.arrays)

    def _trajectory(self) -> dict[str, np.ndarray]:
        """The episodes' trajectories (those that passed perception), aligned at their start.

        An episode's arrays end with its last tick; after it, ``phase`` is DONE, ``q`` its last
        value and the other arrays NaN.
        """
        trajs = [env.traj for env in self.envs if env.traj is not None]
        if not trajs:
            return {}
        n_t = max(len(tr["q"]) for tr in trajs)
        keys = sorted({k for tr in trajs for c in tr["costs"] for k in c})
        out: dict[str, list] = {k: [] for k in ("q", "phase", "pressure", "tip_f", "object")}
        out.update({f"cost_{k}": [] for k in keys})
        for tr in trajs:
            pad = n_t - len(tr["q"])
            q = np.stack(tr["q"]) if tr["q"] else np.zeros((0, self.robot.home().numel()))
            out["q"].append(np.concatenate([q, np.repeat(q[-1:], pad, 0)]) if pad and len(q)
                            else q)  # fmt: skip
            out["phase"].append(np.array(tr["phase"] + [DONE] * pad))
            for key, width in (("pressure", 6), ("tip_f", 3), ("object", 3)):
                rows = [np.asarray(v, dtype=np.float64) for v in tr[key]]
                rows += [np.full(width, np.nan)] * pad
                out[key].append(np.stack(rows))
            for k in keys:
                v = [c.get(k, math.nan) for c in tr["costs"]] + [math.nan] * pad
                out[f"cost_{k}"].append(np.array(v))
        trajectory = {k: np.stack(v, axis=1) for k, v in out.items()}
        trajectory["time"] = np.arange(n_t) * self.config.control_dt
        return trajectory

    def _result(self) -> EpisodeResult:
        """Every episode's outcome (episode order), the trajectories, frames and tick times."""
        outcomes = [env.outcome for env in self.envs]
        data = [env.arrays for env in self.envs] if self.config.record_data else None
        return EpisodeResult(outcomes, self._trajectory(), self.frames, self.tick_wall, data)

    # --------------------------------------------------- episode data (``record_data``)
    # Filled at a few places of the loop, each a single call; all no-ops unless
    # ``record_data``. Field names and shapes: docs/evaluation.md#episode-data.
    def _record_camera(self, b: int, e, relook: bool = False) -> None:
        """Episode ``b``'s camera observations, its GP's prior points and hyperparameters.

        The first look fills ``cam_*`` and ``gp_*``. A later look that replaced the estimate
        (``relook``) fills ``relook_cam_*`` and ``relook_gp_*`` (a later one overwrites them)
        and ``relook_tick``, ``relook_touch_start``, ``relook_free_start``: the tick and the
        touch and free-space rows recorded so far, which the fresh estimate no longer holds.
        """
        if not self.config.record_data or self.config.shape_source == "parametric":
            return
        env = self.envs[b]
        kw, d = {k: v.cpu() for k, v in e.kwargs.items() if torch.is_tensor(v)}, env.data
        n = kw["points"].shape[0]
        all_rows = torch.ones(n, dtype=torch.bool, device="cpu")
        rows = kw["mask"] if kw.get("mask") is not None else all_rows
        pre = "relook_" if relook else ""
        for key in ("points", "normals", "point_noise", "normal_noise", "values"):
            d[f"{pre}cam_{key}"] = kw[key][rows].numpy()
        d[f"{pre}cam_normal_mask"] = kw["normal_mask"][rows].numpy()
        d[f"{pre}gp_prior_points"] = e.prior_points.cpu().numpy()
        d[f"{pre}gp_hyper"] = np.array([e.length_scale, e.variance, e.normal_scale])
        d[f"{pre}gp_center"] = e.center.cpu().numpy()
        d[f"{pre}gp_radius"] = np.array(e.radius)
        if relook:
            d["relook_tick"] = np.array(env.phase_ticks)
            d["relook_touch_start"] = np.array(len(d.get("touch_points", ())))
            d["relook_free_start"] = np.array(len(d.get("free_points", ())))

    def _record(self, env: _Env, key: str, value) -> None:
        if self.config.record_data:
            value = value.cpu().numpy() if torch.is_tensor(value) else value
            env.data[key] = np.array(value, dtype=np.float64)

    def _record_touch(self, env: _Env, i: int, pad: int, point, normal) -> None:
        """One tactile observation of row ``i``, with the noise the GP update gives it."""
        if not self.config.record_data:
            return
        _, _, kw = self._gp_kwargs(None, True, None, PAD_POINT_STD, PAD_NORMAL_STD)
        # every environment ticks once per control tick from tick 0 until it is done
        tick = env.phase_ticks
        for key, v in (("touch_points", point), ("touch_normals", normal), ("touch_pad", pad),
                       ("touch_tick", tick), ("touch_point_noise", float(kw["point_noise"][i, 0])),
                       ("touch_normal_noise", float(kw["normal_noise"][i, 0]))):  # fmt: skip
            env.data.setdefault(key, []).append(v)

    def _record_misses(self, rows: list[int], pos, values, noise) -> None:
        """Free-space observations of the fingertips after a missed guarded move."""
        if not self.config.record_data:
            return
        for i in rows:
            env = self.envs[self._alive[i]]
            for key, v in (("free_points", pos[i]), ("free_values", values[i]),
                           ("free_point_noise", noise[i])):  # fmt: skip
                env.data.setdefault(key, []).extend(v.cpu().numpy())
            # the episode's tick, as the touches' (the attempt's own restarts at each attempt)
            env.data.setdefault("free_tick", []).extend([env.phase_ticks] * len(pos[i]))

    def _record_grasp(self, env: _Env, i: int, potential, rd: TactileReading) -> None:
        """The pad reading at lift-off and the estimate's features at its contact points."""
        if not self.config.record_data:
            return
        d = env.data
        for key in ("points", "normals", "mask", "force", "pressure", "cells"):
            d[f"lift_{key}"] = getattr(rd, key)[0].numpy().copy()
        if self.config.shape_source != "parametric":
            # What the pre-lift check sees (row i's own GP at the contacts, NaN without
            # contact): the last lift's lift_f/grad/var, and every lift of every attempt (the
            # estimate of that attempt), so a scorer learns from lost lifts that a later
            # attempt made good too; ``lifts_held`` is filled in when the episode ends.
            eps = float(env.close_record.get("epsilon") or 0.0)
            inputs = self._scorer_inputs(rd, eps, potential, i)
            for key in ("lift_f", "lift_grad", "lift_var"):
                d[key] = inputs[key][0].numpy().copy()
            for key, v in inputs.items():
                d.setdefault(f"lifts_{key}", []).append(v[0].numpy())
            d.setdefault("lifts_attempt", []).append(env.attempt)

    def _episode_data(self, env: _Env) -> dict[str, np.ndarray]:
        """Every field for every episode (empty sets, NaN where a phase was never reached)."""
        q, p = self.robot.home().numel(), len(PADS)
        shapes = {
            "cam_points": (-1, 3), "cam_normals": (-1, 3), "cam_point_noise": (-1,),
            "cam_normal_noise": (-1, 3, 3), "cam_values": (-1,), "cam_normal_mask": (-1,),
            "gp_prior_points": (-1, 3), "gp_hyper": (3,), "gp_center": (3,), "gp_radius": (),
            "touch_points": (-1, 3), "touch_normals": (-1, 3), "touch_pad": (-1,),
            "touch_tick": (-1,), "touch_point_noise": (-1,), "touch_normal_noise": (-1,),
            "free_points": (-1, 3), "free_values": (-1,), "free_point_noise": (-1,),
            "free_tick": (-1,), "q_close": (q,), "q_hold": (q,),
            "lift_points": (p, 3), "lift_normals": (p, 3), "lift_mask": (p,),
            "lift_force": (p,), "lift_pressure": (p,), "lift_cells": (p, *CELLS),
            "lift_f": (p,), "lift_grad": (p, 3), "lift_var": (p,),
            "relook_cam_points": (-1, 3), "relook_cam_normals": (-1, 3),
            "relook_cam_point_noise": (-1,), "relook_cam_normal_noise": (-1, 3, 3),
            "relook_cam_values": (-1,), "relook_cam_normal_mask": (-1,),
            "relook_gp_prior_points": (-1, 3), "relook_gp_hyper": (3,), "relook_gp_center": (3,),
            "relook_gp_radius": (), "relook_tick": (), "relook_touch_start": (),
            "relook_free_start": (), "lifts_attempt": (-1,), "lifts_held": (-1,),
            **{f"lifts_{k}": (-1, *shape) for k, shape in FEATURE_INPUTS.items()},
        }  # fmt: skip
        data = dict(env.data)
        if "lifts_attempt" in data:  # only the final attempt's lift can have held
            held = env.outcome is not None and env.outcome.success
            data["lifts_held"] = [held and a == env.attempt for a in data["lifts_attempt"]]
        out = {}
        for key, shape in shapes.items():
            if key.endswith("_mask") or key == "lifts_held":
                dtype, fill = np.bool_, False
            elif key in ("touch_pad", "touch_tick", "free_tick", "lifts_attempt"):
                dtype, fill = np.int32, 0
            elif key in ("relook_tick", "relook_touch_start", "relook_free_start"):
                dtype, fill = np.int32, -1  # -1: no look replaced the first one
            else:
                dtype, fill = np.float32, np.nan
            v = data.get(key)
            if v is None:
                v = np.full([0 if n < 0 else n for n in shape], fill, dtype=dtype)
            out[key] = np.asarray(v, dtype=dtype).reshape(shape)
        out["grasped"] = np.array("lift_points" in data)
        return out


def run_episodes(
    objects: list[ObjectSpec], config: EpisodeConfig | None = None, **kwargs
) -> EpisodeResult:
    """Build and run a batch of episodes (see :class:`GraspEpisodes`)."""
    return GraspEpisodes(objects, config, **kwargs).run()
