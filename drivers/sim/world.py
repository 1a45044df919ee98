"""The simulated bench: a pymunk world seen from above, on virtual time.

Contents, in bench mm (x right, y down, origin at the barrier centre):
- the part, a dynamic disc held to the table by planar friction (a pivot and a gear joint
  to the static body with `max_bias = 0` and bounded force, pymunk's top-down trick);
- the barrier, static segments around a circle (fibres pass through it: the tips do not
  collide with it);
- three pushers: each a carriage moving along its axis and carrying a fibre tip, a small
  kinematic disc. The fibre is compliant along its axis: when the tip presses the part with
  more than the fibre's bending force (the part is blocked by the barrier; the part's inertia
  is left out, see `_fibre_bends`), the tip stops and the fibre bends while the carriage goes
  on; the bend relaxes as the carriage retracts.

Time is virtual. Each carriage follows a `Motion` (stage position over time); `advance_to`
moves the clock, and steps the physics only while a tip is near the part or the part is
moving; otherwise carriages jump along their motions analytically. Nothing sleeps.

Stochasticity comes from where the real bench gets it: the friction coefficients and
adhesion are drawn anew for every push (each forward move of a carriage from home) from the
world's own seeded generator. With a fixed step and one solver thread, pymunk is
deterministic: the same seed gives the same world, bit for bit.

A Ctrl-C (or any exception) during a push stops it and leaves a world that pushes on: see
`_safe_to_interrupt`.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pymunk

from ..geometry import BenchGeometry, GeometryConfig
from ..motion import NS_PER_S, Motion
from .c_callbacks import raising_what_c_drops, stop_signals_deferred
from .config import NEAR_MARGIN_MM, SimConfig

GRAVITY_MM_S2 = 9810.0
PART_MASS = 1.0
_REST_SPEED_MM_S = 1e-4
_REST_SPIN_RAD_S = 1e-3
TIP_OVERLAP_TOLERANCE_MM = 1e-3  # a part at rest against a tip overlaps it by the slop
_SETTLE_DT_S = 0.01
_MAX_SETTLE_STEPS = 8

_PART, _BARRIER, _TIP = 0b001, 0b010, 0b100


def _safe_to_interrupt(method):
    """Decorate a `SimWorld` method that steps the pymunk space or adds to it or removes from
    it (where pymunk runs Python from C, and changes can be left half done), so that a Ctrl-C
    that comes anywhere inside it stops it: one that pymunk's callbacks or finalizers dropped
    is raised on the way out (`raising_what_c_drops`), and an exception from any line
    (pymunk's included) leaves a world that goes on working (`SimWorld._make_whole`)."""
    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        if self.space is None:
            raise RuntimeError(f"SimWorld.{method.__name__}: the simulated world is closed")
        with raising_what_c_drops():
            try:
                return method(self, *args, **kwargs)
            except BaseException:
                self._make_whole()
                raise
    return guarded


def _space_only_the_collector_frees() -> pymunk.Space:
    """A new pymunk space in a reference cycle of its own, as pymunk's bodies, shapes and
    joints are (each through its cffi handle): only the garbage collector, which holds the
    stop signals while it runs (`drivers.sim.c_callbacks`), frees it, or its last reference
    going after `_let_go_of`. Its finalizer runs Python from C (pymunk lists the space's shapes
    through a callback); a Ctrl-C there skipped a shape, the space was freed with that shape
    still pointing at it, and a later collection aborted in Chipmunk (`!space->locked`) or
    crashed. Left to reference counting, the finalizer ran wherever the last reference went:
    a world whose construction a Ctrl-C cut short, an unclosed world's traceback let go."""
    space = pymunk.Space()
    space._microbench_self = space
    return space


def _let_go_of(space: pymunk.Space) -> None:
    """Break `space`'s own cycle: it is freed when its last reference goes. Call it with the
    stop signals held (`stop_signals_deferred`), where those references are dropped."""
    space._microbench_self = None


class SimWorld:
    """The physics of the bench. Stages drive carriages through `set_motion`; the camera
    reads `part_position_mm`; `advance_to` moves virtual time forward."""

    def __init__(self, design: GeometryConfig, physics: SimConfig, seed: int) -> None:
        self.design = design
        self.physics = physics
        self.geometry = BenchGeometry.from_design(design)
        self.rng = np.random.default_rng(seed)
        self.time_ns = 0
        self.physics_steps = 0

        g = self.geometry
        self.axis_home_mm = [g.px_to_mm(*p.home_px) for p in g.pushers]
        self.axis_dir = [p.direction for p in g.pushers]
        self.motions: list[Motion] = [Motion.still(0.0, 0) for _ in g.pushers]
        self.tip_stage_mm: list[float] = [0.0] * len(g.pushers)  # the carriage less the bend
        self._build_space()
        self._draw_contact_conditions()

    def _build_space(self) -> None:
        """A new pymunk space holding the part (at the origin, at rest, with no table
        friction yet), the barrier and the tips (where `tip_stage_mm` puts them, with no
        friction yet); no glue."""
        design, physics = self.design, self.physics
        space = _space_only_the_collector_frees()
        space.iterations = 20
        space.collision_slop = 1e-4
        space.collision_bias = 0.0  # resolve any overlap within one step: quasi-static contact
        space.damping = 1.0
        self.space = space

        # The part, with planar friction to the table.
        self.part = pymunk.Body(PART_MASS, pymunk.moment_for_circle(PART_MASS, 0, design.part_radius_mm))
        self.part_shape = pymunk.Circle(self.part, design.part_radius_mm)
        self.part_shape.friction = 1.0
        self.part_shape.filter = pymunk.ShapeFilter(categories=_PART, mask=_BARRIER | _TIP)
        self._bias_dt_s = 0.0  # the length of the step whose overlaps the part's bias corrects
        self._part_held_back = False  # `_integrate_part` is the part's position update
        space.add(self.part, self.part_shape)
        self._slide = self._spin = None
        self._add_table_friction(0.0)

        # The barrier: segments whose inner faces lie on the barrier circle.
        n = design.barrier_segments
        thickness = 0.2
        reach = (design.barrier_radius_mm + thickness) / math.cos(math.pi / n)
        self.barrier_shapes = []
        for k in range(n):
            a0, a1 = 2 * math.pi * k / n, 2 * math.pi * (k + 1) / n
            p0 = (reach * math.cos(a0), reach * math.sin(a0))
            p1 = (reach * math.cos(a1), reach * math.sin(a1))
            seg = pymunk.Segment(space.static_body, p0, p1, thickness)
            seg.filter = pymunk.ShapeFilter(categories=_BARRIER, mask=_PART)
            seg.friction = physics.barrier_friction
            self.barrier_shapes.append(seg)
        space.add(*self.barrier_shapes)

        # The pushers' tips.
        self.tips: list[pymunk.Body] = []
        self.tip_shapes: list[pymunk.Circle] = []
        for i in range(len(self.geometry.pushers)):
            tip = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            tip.position = self._axis_point(i, self.tip_stage_mm[i])
            shape = pymunk.Circle(tip, design.tip_radius_mm)
            shape.filter = pymunk.ShapeFilter(categories=_TIP, mask=_PART)
            space.add(tip, shape)
            self.tips.append(tip)
            self.tip_shapes.append(shape)
        self._adhesion: list[tuple[pymunk.Constraint, float, int] | None] = [None] * len(self.tips)

    def _add_table_friction(self, force: float) -> None:
        """(Re)create the part's planar friction joints with the given maximum force."""
        if self._slide is not None:
            self.space.remove(self._slide, self._spin)
        self._slide = pymunk.PivotJoint(self.space.static_body, self.part, (0, 0), (0, 0))
        self._slide.max_bias = 0.0
        self._slide.max_force = force
        self._spin = pymunk.GearJoint(self.space.static_body, self.part, 0.0, 1.0)
        self._spin.max_bias = 0.0
        self._spin.max_force = force * self.design.part_radius_mm * 2.0 / 3.0
        self.space.add(self._slide, self._spin)

    def _space_step(self, dt: float) -> None:
        """`space.step(dt)`, the part's overlap correction never scaled up: for a step longer
        than the one before, the part moves by `_integrate_part`; else by pymunk's own C update
        (a Python update in every step cost 11 % of the push rate)."""
        held_back = 0 < self._bias_dt_s < dt
        if held_back != self._part_held_back:
            self.part.position_func = (self._integrate_part if held_back
                                       else pymunk.Body.update_position)  # the C default
            self._part_held_back = held_back
        self.space.step(dt)
        self._bias_dt_s = dt

    def _integrate_part(self, body: pymunk.Body, dt: float) -> None:
        """The part's position update (pymunk's `position_func`) in a step longer than the one
        before (`_space_step`), run from C.

        Chipmunk resolves an overlap found in one step with a bias velocity (overlap / that
        step's length, `collision_bias = 0`) that it adds to the body's velocity when it moves
        it at the start of the next step, over the next step's length: after a short step (a
        fast push) the correction is scaled up by the ratio of the steps and flings the part
        (a 0.05 mm push at 100 mm/s, after steps of 0.5 ms, moved it by up to 1 mm in the
        first 10 ms step of the retract). Here a correction is never scaled up: the part is
        moved by what the step that found the overlap asked for. (After a step longer than
        this one the correction comes scaled down; it is left as pymunk makes it: the part is
        resolved over a few steps, and the default world's trajectories keep their shape.)"""
        p0, a0 = body.position, body.angle
        v, w = body.velocity, body.angular_velocity
        pymunk.Body.update_position(body, dt)  # p0 + (v + v_bias) dt; clears the bias
        k = self._bias_dt_s / dt  # the step that found the overlaps, over this one
        p1, a1 = body.position, body.angle
        body.position = p0 + v * dt + (p1 - p0 - v * dt) * k
        body.angle = a0 + w * dt + (a1 - a0 - w * dt) * k

    def _forget_warm_start(self) -> None:
        """Drop the impulses pymunk caches between steps (contacts and friction joints).

        pymunk warm-starts each step with the previous step's impulses scaled by the ratio
        of the steps; across a change of step length (a slow push followed by a fast
        retract) that flings the part. Removing and re-adding the part's shape and joints
        clears the cache."""
        self.space.remove(self.part_shape)
        self.space.add(self.part_shape)
        self._add_table_friction(self._friction_force)

    # --- state ------------------------------------------------------------------------
    @property
    def part_position_mm(self) -> tuple[float, float]:
        p = self.part.position
        return (float(p.x), float(p.y))

    def carriage_mm(self, pusher: int, t_ns: int | None = None) -> float:
        """Stage position of pusher `pusher` at `t_ns` (default: now), in mm."""
        return self.motions[pusher].position_mm(self.time_ns if t_ns is None else t_ns)

    def tip_position_mm(self, pusher: int) -> tuple[float, float]:
        return self._axis_point(pusher, self.tip_stage_mm[pusher])

    def _axis_point(self, pusher: int, stage_mm: float) -> tuple[float, float]:
        hx, hy = self.axis_home_mm[pusher]
        ux, uy = self.axis_dir[pusher]
        return (hx + stage_mm * ux, hy + stage_mm * uy)

    def place_part(self, x_mm: float, y_mm: float) -> None:
        """Put the part at rest at (x_mm, y_mm); raises ValueError outside the barrier or on a
        tip (the physics would throw the part off it; retract the tip first)."""
        r = math.hypot(x_mm, y_mm)
        if r > self.geometry.centroid_radius_mm + 1e-9:
            raise ValueError(
                f"part position ({x_mm:.4f}, {y_mm:.4f}) mm is {r:.4f} mm from the centre, "
                f"outside the reachable disc of radius {self.geometry.centroid_radius_mm:.4f} mm")
        width = self.geometry.contact_width_mm
        for i in range(len(self.tips)):
            tx, ty = self.tip_position_mm(i)
            overlap = width - math.hypot(x_mm - tx, y_mm - ty)
            if overlap > TIP_OVERLAP_TOLERANCE_MM:
                raise ValueError(
                    f"part position ({x_mm:.4f}, {y_mm:.4f}) mm overlaps the tip of pusher {i} "
                    f"at ({tx:.4f}, {ty:.4f}) mm by {overlap:.4f} mm; retract the tip first")
        self._set_part(x_mm, y_mm)

    def _set_part(self, x_mm: float, y_mm: float) -> None:
        self.part.position = (x_mm, y_mm)
        self.part.velocity = (0.0, 0.0)
        self.part.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(self.part)

    # --- driving ----------------------------------------------------------------------
    @_safe_to_interrupt
    def set_motion(self, pusher: int, motion: Motion) -> None:
        """Make carriage `pusher` follow `motion` from now on (its start must be now)."""
        current = self.carriage_mm(pusher)
        previous = self.motions[pusher]
        # A push begins with the first forward move after a retract or a rest, wherever the
        # retract position (push.home_mm) is: its contact conditions are drawn then, once.
        if motion.target_mm > current and not previous.target_mm > previous.start_mm:
            self._draw_contact_conditions()
        if motion.target_mm < current and self._adhesion[pusher] is None:
            self._maybe_stick(pusher)
        self.motions[pusher] = motion

    def _draw_contact_conditions(self) -> None:
        ph = self.physics
        spread = ph.friction_spread

        def draw(mean: float) -> float:
            return float(mean * math.exp(self.rng.normal(0.0, spread) - spread * spread / 2))

        mu_table = draw(ph.table_friction)
        friction_force = mu_table * PART_MASS * GRAVITY_MM_S2
        self._slide.max_force = friction_force
        self._spin.max_force = friction_force * self.design.part_radius_mm * 2.0 / 3.0
        self._last_dt_ns = 0
        tip_mu = draw(ph.tip_friction) if ph.tip_friction > 0 else 0.0
        for shape in self.tip_shapes:
            shape.friction = tip_mu
        self._bend_force = ph.fibre_force_ratio * friction_force
        self._friction_force = friction_force

    def _in_contact(self, pusher: int) -> bool:
        tx, ty = self.tip_position_mm(pusher)
        px, py = self.part_position_mm
        gap = math.hypot(px - tx, py - ty) - self.geometry.contact_width_mm
        return gap <= 2e-3

    def _maybe_stick(self, pusher: int) -> None:
        ph = self.physics
        if ph.adhesion_probability <= 0 or not self._in_contact(pusher):
            return
        if self.rng.random() >= ph.adhesion_probability:
            return
        distance_mm = float(self.rng.exponential(ph.adhesion_mean_mm))
        glue = pymunk.PivotJoint(self.tips[pusher], self.part, self.tips[pusher].position)
        glue.max_force = self._friction_force * 1.5
        glue.max_bias = 0.0
        self.space.add(glue)
        self._adhesion[pusher] = (glue, self.carriage_mm(pusher) - distance_mm, pusher)

    def _release_times_ns(self, t0: int) -> list[int]:
        """When each carriage holding the part by adhesion reaches its release point (after
        `t0`), so that a step ends there and the part is dragged the drawn distance."""
        times = []
        for i, held in enumerate(self._adhesion):
            if held is None:
                continue
            m = self.motions[i]
            release_mm = held[1]
            if m.signed_velocity < 0 and m.target_mm < release_mm < m.position_mm(t0):
                fraction = (m.start_mm - release_mm) / (m.start_mm - m.target_mm)
                t = m.start_ns + math.ceil(fraction * (m.end_ns - m.start_ns))
                if t > t0:
                    times.append(t)
        return times

    def _release_adhesion(self, dt_s: float) -> None:
        """Let go of a part whose glued tip has reached its release point (or stopped).

        Chipmunk moves a body by the velocity it had at the end of the step before, so the
        glue's last pull would show only in the next step, over that step's length: about one
        `physics_step_mm` at the retract speed, whatever distance was drawn. The part is moved
        by that velocity over the step that gave it (`dt_s`) and stops there: its coast under
        table friction, v^2 / (2 mu g), is under 0.005 mm at the default retract velocity.
        """
        for i, held in enumerate(self._adhesion):
            if held is None:
                continue
            glue, release_mm, _ = held
            if self.carriage_mm(i) <= release_mm or not self.motions[i].is_moving(self.time_ns):
                self.space.remove(glue)
                self._adhesion[i] = None
                vx, vy = self.part.velocity
                x, y = self.part.position
                self.part.position = (x + vx * dt_s, y + vy * dt_s)
                self.part.velocity = (0.0, 0.0)
                self.space.reindex_shapes_for_body(self.part)

    # --- time -------------------------------------------------------------------------
    def _part_at_rest(self, velocity: pymunk.Vec2d | None = None) -> bool:
        """Whether the part is at rest; `velocity`, if given, is its velocity read just now."""
        v = self.part.velocity if velocity is None else velocity
        return (abs(v.x) < _REST_SPEED_MM_S and abs(v.y) < _REST_SPEED_MM_S
                and abs(self.part.angular_velocity) < _REST_SPIN_RAD_S)

    def _tips_relaxed(self) -> bool:
        t = self.time_ns
        return all(abs(s - m.position_mm(t)) < 1e-9 for s, m in zip(self.tip_stage_mm, self.motions))

    def _first_near_ns(self, pusher: int, t0: int, t1: int) -> int | None:
        """Earliest time in [t0, t1] at which the tip of `pusher` comes near the part."""
        motion = self.motions[pusher]
        if motion.end_ns <= t0:
            return None  # a still tip next to a part at rest changes nothing
        hx, hy = self.axis_home_mm[pusher]
        ux, uy = self.axis_dir[pusher]
        px, py = self.part_position_mm
        dx, dy = px - hx, py - hy
        along = dx * ux + dy * uy
        perp = abs(dx * uy - dy * ux)
        reach = self.geometry.contact_width_mm + NEAR_MARGIN_MM
        if perp >= reach:
            return None
        half = math.sqrt(reach * reach - perp * perp)
        lo, hi = along - half, along + half
        # The carriage moves at constant speed only until its motion ends: interpolate over
        # [t0, end] when the motion ends before t1 (after it the carriage holds still).
        t1 = min(t1, motion.end_ns)
        s0, s1 = motion.position_mm(t0), motion.position_mm(t1)
        if lo <= s0 <= hi:
            return t0
        if max(s0, s1) < lo or min(s0, s1) > hi:
            return None
        boundary = lo if s1 > s0 else hi
        fraction = (boundary - s0) / (s1 - s0)
        return min(t1, max(t0, t0 + int(fraction * (t1 - t0))))

    def _place_tips(self, t_ns: int) -> None:
        """Jump every tip whose carriage moved to where its carriage is at `t_ns`."""
        for i, tip in enumerate(self.tips):
            stage_mm = self.motions[i].position_mm(t_ns)
            if stage_mm != self.tip_stage_mm[i]:
                self.tip_stage_mm[i] = stage_mm
                tip.position = self._axis_point(i, stage_mm)
                self.space.reindex_shapes_for_body(tip)

    def _make_whole(self) -> None:
        """Rebuild the pymunk space after an exception cut a change to it short: pymunk's own
        bookkeeping (`Space.add`, `Space.remove`) is not safe to interrupt, nor are ours. The
        part keeps its pose and velocity, every tip is put still where its stage is, the
        contact conditions drawn for the push stay, glue lets go, and the next step starts
        without pymunk's warm start."""
        position, angle = self.part.position, self.part.angle
        velocity, spin = self.part.velocity, self.part.angular_velocity
        tip_friction = self.tip_shapes[0].friction
        # Built whole, with the stop signals held. The old space is left to the collector: the
        # traceback may still hold it (in pymunk's frames).
        with stop_signals_deferred():
            self._build_space()
        self.part.position, self.part.angle = position, angle
        self.part.velocity, self.part.angular_velocity = velocity, spin
        self.space.reindex_shapes_for_body(self.part)
        self._add_table_friction(self._friction_force)
        for shape in self.tip_shapes:
            shape.friction = tip_friction
        self._last_dt_ns = 0

    @_safe_to_interrupt
    def advance_to(self, t_ns: int) -> None:
        """Move virtual time to `t_ns`, stepping the physics where anything can happen (see
        `_safe_to_interrupt` for a Ctrl-C that comes meanwhile)."""
        motions = self.motions
        while self.time_ns < t_ns:
            now = self.time_ns
            part_velocity = self.part.velocity  # read once, for the test and for `_step`
            if (self._part_at_rest(part_velocity) and self._tips_relaxed()
                    and not any(self._adhesion)):
                jump_to = t_ns
                for i, motion in enumerate(motions):
                    if motion.end_ns > now:
                        near = self._first_near_ns(i, now, t_ns)
                        if near is not None and near < jump_to:
                            jump_to = near
                if jump_to > now:
                    self.time_ns = jump_to
                    self._place_tips(jump_to)
                    continue
            self._step(t_ns, part_velocity)

    def _step(self, limit_ns: int, part_velocity: pymunk.Vec2d) -> None:
        """One physics step of equal length within the current motion segment; `part_velocity`
        is the part's velocity before it (for `_fibre_bends`).

        Steps are sized so the fastest moving tip travels `physics_step_mm`, rounded so
        that the segment (up to the next motion end or `limit_ns`) divides evenly: no
        sliver steps, whose bounded joint impulses would let the light tips fly off.
        """
        t0 = self.time_ns
        motions = self.motions
        active = [i for i, m in enumerate(motions)
                  if t0 < m.end_ns or self.tip_stage_mm[i] != m.position_mm(t0)]
        segment_end = min([limit_ns, *(motions[i].end_ns for i in active if t0 < motions[i].end_ns),
                           *self._release_times_ns(t0)])
        speed = max((abs(motions[i].velocity_at(t0)) for i in active), default=0.0)
        nominal_ns = (self.physics.physics_step_mm / speed if speed > 0 else _SETTLE_DT_S) * NS_PER_S
        n_steps = max(1, math.ceil((segment_end - t0) / nominal_ns))
        t1 = t0 + max(1, (segment_end - t0) // n_steps)
        if abs((t1 - t0) - self._last_dt_ns) > 1e-3 * (t1 - t0):
            self._forget_warm_start()
        self._last_dt_ns = t1 - t0
        dt = (t1 - t0) / NS_PER_S
        planned = []
        for i in active:
            c0 = motions[i].position_mm(t0)
            c1 = motions[i].position_mm(t1)
            s0 = self.tip_stage_mm[i]
            # Forwards the tip moves with the carriage (a bend stays); backwards the bend
            # relaxes first: the tip stays until the carriage is back where the tip is.
            s1 = s0 + (c1 - c0) if c1 >= c0 else min(s0, c1)
            a, b = self._axis_point(i, s0), self._axis_point(i, s1)
            tip = self.tips[i]
            tip.position = a
            tip.velocity = ((b[0] - a[0]) / dt, (b[1] - a[1]) / dt)
            planned.append(s1)
        self._space_step(dt)
        self.physics_steps += 1
        self.time_ns = t1
        for i, s1 in zip(active, planned):
            s0 = self.tip_stage_mm[i]
            if s1 > s0 and self._fibre_bends(i, dt, part_velocity):
                s1 = s0  # the part is blocked: the fibre bends and the tip stays
            self.tip_stage_mm[i] = s1
            tip = self.tips[i]
            tip.position = self._axis_point(i, s1)
            tip.velocity = (0.0, 0.0)
        self._release_adhesion(dt)
        self._keep_inside_barrier()
        if all(t1 >= m.end_ns for m in motions):
            self._settle()

    def _keep_inside_barrier(self) -> None:
        """Put a part that this step squeezed into the barrier (by at most one step's
        travel, before the fibre bent) back against it, as the barrier's rebound would."""
        x, y = self.part_position_mm
        r = math.hypot(x, y)
        limit = self.geometry.centroid_radius_mm
        if r > limit:
            self.part.position = (x * limit / r, y * limit / r)
            self.space.reindex_shapes_for_body(self.part)

    def _fibre_bends(self, pusher: int, dt: float, part_velocity: pymunk.Vec2d) -> bool:
        """Whether the tip of `pusher` pressed the part with more than the fibre's bending force
        in the last step, the part's inertia left out; `part_velocity` is the part's velocity
        before the step.

        The part's momentum changed by the tip's impulse plus what everything else put against
        it (table friction, barrier, other tips): the tip's impulse less that change is the
        resistance the tip pressed against. In a quasi-static world the two would be equal;
        they differ by the part's momentum change, and the fibre bends only when both exceed
        the bending force: the smaller of the two leaves the inertia out, whether the tip
        speeds the part up or the barrier stops it. The tip's impulse alone made a free part
        bend the fibre at fast pushes: a part at rest that the tip sets moving at its speed
        takes m v within one step, over a short step a force of m v^2 / physics_step_mm, 2-47
        times the bending force from 15-20 mm/s on, and a free 1 mm push came up short (0.77 mm
        at 20 mm/s, 0.87 at 50, 0.94 at 100). A free part's resistance is its table friction,
        1 / fibre_force_ratio (at most 1 / 1.05) of the bending force at any push velocity; a
        part that the barrier stops is judged by the tip's own impulse, as before. The fibre
        bends only where it bent before, and in the default world (0.5 mm/s), where the tip's
        impulse never reached the bending force, nothing changed.

        pymunk runs the callback from C, where what it raises is dropped: the callers'
        `_safe_to_interrupt` raises it after."""
        impulses = []
        self.tips[pusher].each_arbiter(lambda arbiter: impulses.append(arbiter.total_impulse))
        if sum(map(abs, impulses), 0.0) / dt <= self._bend_force:  # abs: the length
            return False  # the common case, decided without the part's momentum
        on_part = -sum(impulses, pymunk.Vec2d(0.0, 0.0))  # total_impulse is the tip's
        resistance = on_part - (self.part.velocity - part_velocity) * PART_MASS
        return resistance.length / dt > self._bend_force

    def _settle(self) -> None:
        """With every carriage still, let the contacts finish and bring the part to rest.

        Collisions are found at the start of a step, so the step in which a tip first
        overlaps the part is resolved in the next one; after the last move, steps of the
        same length with the tips still let that happen (at most a few). They take no virtual
        time: the part stops within microseconds under table friction, far below a frame
        period. Then the part is put at rest.

        The part is put at rest before them too, so that they move it only by pymunk's
        correction of the overlaps (its bias velocity, which this leaves). The part leaves the
        last push step at the tip's velocity whenever the bounded table friction gave way
        within the solver's iterations (a fast push, from about 2 mm/s; or a long one, whose
        warm-started friction impulse reaches its bound), and Chipmunk moves a body by its
        velocity at the start of the next step, before friction acts: the first settle step
        carried the part on by up to one `physics_step_mm` past the stopped tip (a 0.05 mm
        push at 5 mm/s moved it by up to 0.1 mm), where Coulomb friction stops it within
        v^2 / (2 mu g), 0.004 mm at 5 mm/s. A part already at rest (`_part_at_rest`) keeps
        its rounding-level velocity, which moves it by nothing that shows.
        """
        if not self._part_at_rest():
            self.part.velocity = (0.0, 0.0)
            self.part.angular_velocity = 0.0
        dt = self._last_dt_ns / NS_PER_S if self._last_dt_ns else _SETTLE_DT_S
        for _ in range(_MAX_SETTLE_STEPS):
            if not self._overlapping():
                break
            self._space_step(dt)
            self.physics_steps += 1
            self._keep_inside_barrier()
        self.part.velocity = (0.0, 0.0)
        self.part.angular_velocity = 0.0

    def _overlapping(self) -> bool:
        """Whether a tip overlaps the part by more than the collision slop."""
        px, py = self.part_position_mm
        width = self.geometry.contact_width_mm - 2 * self.space.collision_slop
        for i in range(len(self.tips)):
            tx, ty = self.tip_position_mm(i)
            if (px - tx) ** 2 + (py - ty) ** 2 < width * width:
                return True
        return False

    def close(self) -> None:
        """Let go of the pymunk space and everything in it: the space is freed now, whole
        (its own cycle broken, `_let_go_of`), with the stop signals held
        (`stop_signals_deferred`) and what its finalizer drops raised after; the bodies,
        shapes and joints, each in a reference cycle, at the next garbage collection, which
        holds the stop signals too (`drivers.sim.c_callbacks`). The world can do nothing more
        after (its physics methods raise RuntimeError). Idempotent."""
        if self.space is None:
            return
        with stop_signals_deferred(), raising_what_c_drops():
            _let_go_of(self.space)
            self.part.position_func = pymunk.Body.update_position  # no cycle through the world
            self.space = self.part = self.part_shape = self._slide = self._spin = None
            self.barrier_shapes, self.tips, self.tip_shapes = [], [], []
            self._adhesion = []

    # --- checkpoints ----------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything that makes the world's future, as plain numbers and strings (no
        pickle). Only taken between pushes, when the part and the tips are at rest."""
        if not (self._part_at_rest() and self._tips_relaxed() and not any(self._adhesion)):
            raise RuntimeError("the simulated world can be saved only between pushes, at rest")
        return {
            "time_ns": int(self.time_ns),
            "physics_steps": int(self.physics_steps),
            "rng": json.dumps(self.rng.bit_generator.state),
            "part": [*self.part_position_mm, float(self.part.angle)],
            "motions": [[m.start_mm, m.start_ns, m.target_mm, m.velocity_mm_s] for m in self.motions],
            "tip_stage_mm": list(self.tip_stage_mm),
            "friction_force": float(self._friction_force),
            "tip_friction": float(self.tip_shapes[0].friction),
            "last_dt_ns": int(self._last_dt_ns),
        }

    @_safe_to_interrupt
    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()` into a world built with the same design and physics.
        ValueError, the world unchanged, for a state with a pusher moving or its tip away from
        its carriage (`state_dict` is taken between pushes only: an edited or foreign state),
        or with a pose, force or friction not finite or a force below 0 (which would make
        Chipmunk abort the process)."""
        time_ns = int(state["time_ns"])
        motions = [Motion(float(a), int(b), float(c), float(d)) for a, b, c, d in state["motions"]]
        tips = [float(v) for v in state["tip_stage_mm"]]
        if len(motions) != len(self.tips) or len(tips) != len(self.tips):
            raise ValueError(f"the world state has {len(motions)} motions and {len(tips)} tips "
                             f"for {len(self.tips)} pushers")
        part = [float(v) for v in state["part"]]
        if len(part) != 3:  # refused here, before anything is restored
            raise ValueError(f"the world state has a part pose of {len(part)} numbers {part}, "
                             "not x, y and angle")
        friction_force, tip_friction = float(state["friction_force"]), float(state["tip_friction"])
        # Chipmunk aborts the process on a negative or NaN force or friction: refuse them here
        if not all(math.isfinite(v) for v in (*part, *tips, friction_force, tip_friction)) \
                or friction_force < 0 or tip_friction < 0:
            raise ValueError(f"the world state has a part pose {part}, tips {tips}, friction "
                             f"force {friction_force!r} or tip friction {tip_friction!r} that is "
                             "not a finite number (the forces not below 0)")
        moving = [i for i, (m, tip) in enumerate(zip(motions, tips))
                  if m.end_ns > time_ns or abs(tip - m.position_mm(time_ns)) >= 1e-9]
        if moving:
            raise ValueError(f"the world state has pusher {moving[0]} moving, or its tip away "
                             "from its carriage: a state is taken between pushes only")
        self.time_ns = time_ns
        self.physics_steps = int(state["physics_steps"])
        self.rng.bit_generator.state = json.loads(str(state["rng"]))
        x, y, angle = part
        self.part.angle = angle
        self._set_part(x, y)  # where the state had it, against a tip it may be resting on
        self.motions = motions
        self.tip_stage_mm = tips
        for i, tip in enumerate(self.tips):
            tip.position = self._axis_point(i, self.tip_stage_mm[i])
            self.space.reindex_shapes_for_body(tip)
        self._friction_force = friction_force
        self._bend_force = self.physics.fibre_force_ratio * self._friction_force
        for shape in self.tip_shapes:
            shape.friction = tip_friction
        self._forget_warm_start()
        self._last_dt_ns = int(state["last_dt_ns"])
