"""Sequences for tracking (``mpf6d synth --sequences N --sequence-length L``): one scene seen by a moving
camera, frame after frame, with moving objects, an occluder that passes and objects that leave the view
and come back.

A sequence is planned once from the generator of (seed, "sequence", k) (:func:`sequence_rng`): the world
layout — objects, clutter, light, backdrop — is :func:`mpf6d.render.scene.sample_scene`'s (without its
floating occluder, which a moving camera could run into), then the motion parameters are drawn. Every
frame is then a pure function of (seed, k, frame index): its camera and object poses are closed-form
functions of the frame index, the events of the event cycles up to it come from generators of their own
(seed, k, cycle), and its sensor noise from the generator of (seed, k, frame) (:func:`frame_noise_rng`).
Nothing depends on the sequence's length, so a longer sequence begins with the frames of a shorter one.

Motion model (per frame at 30 frames/s; the magnitudes are :class:`~mpf6d.render.config.SequenceMotion`):

- **Camera**: the eye orbits the scene centre at the sampled distance and elevation — the azimuth advances
  at a random speed (``table`` layout; in ``float`` it swings back and forth so that the backdrop stays
  behind the objects) — while elevation, distance and roll vary as sinusoids of random phase and the orbit
  centre wanders by a centimetre. Each sinusoid's frequency is capped so that its change per frame stays
  under its cap: the eye moves at most 2 cm a frame and the view turns at most 3° (including the pans).
- **Moving objects**: 1–2 objects (those that fit) slide along a slow Lissajous path within a few
  centimetres of their place and turn about their vertical axis (``table``), or drift and tumble (``float``);
  a mover's reach (its footprint or bounding sphere grown by its path) never meets another object's, so
  nothing interpenetrates.
- **Events**, in cycles: an **occluder pass** — a patterned panel slides in front of one object (between
  the camera and it, at a fraction of its depth), rests there covering it completely, and slides on out
  of the image — then a **pan**: the view turns away (yaw or pitch, whichever needs the least) until one
  object is out of the image, holds, and turns back. The first pass is centred on frame 9–14 and over by
  frame 24, so a sequence of 30 frames or more always has an object fully hidden that was visible before
  and is visible again after; the first pan follows. The world is fixed meanwhile: the light is a
  world direction, the backdrop/table is world geometry and the far background is an environment map (a
  mirrored tiling of the sequence's far image over world directions), so it moves with the view.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mpf6d.render.config import SequenceMotion, SynthConfig
from mpf6d.render.renderer import Lighting
from mpf6d.render.scene import (PLACEMENT_TRIES, VIEW_MARGIN, Geometry, Placed, Scene, look_at, random_rotation,
                                sample_scene)

SEQUENCE_CODE = 2  # (seed, 2, k): the sequence's world and motion (frames of a split use 0/1)
SEQUENCE_FRAME_CODE = 3  # (seed, 3, k, frame): the frame's sensor noise
SEQUENCE_EVENT_CODE = 4  # (seed, 4, k, cycle): the events of an event cycle
# How close (m) the eye's orbit may come to a clutter shape's bounding sphere (closer ones are left out).
EYE_CLEARANCE = 0.1
# A mover keeps this far (m) from every other object's footprint / bounding sphere.
MOVER_CLEARANCE = 0.005
# The pan is held this far (degrees) past the angle that takes the object just out of the image.
PAN_MARGIN_DEG = 3.0
# The occluder panel: its half size is this many times the radius of its object's shadow on it.
OCCLUDER_COVER = 1.6
OCCLUDER_NEAR = 0.06  # the panel's nearest point stays this far in front of the camera (m)
OCCLUDER_SLACK = 0.02  # the panel starts and ends this far (m, at its depth) outside the image


def sequence_rng(seed: int, k: int) -> np.random.Generator:
    """The generator of sequence ``k``'s world and motion."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SEQUENCE_CODE, int(k)]))


def frame_noise_rng(seed: int, k: int, frame: int) -> np.random.Generator:
    """The generator of frame ``frame`` of sequence ``k``: its sensor noise."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SEQUENCE_FRAME_CODE, int(k), int(frame)]))


def _cycle_rng(seed: int, k: int, cycle: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), SEQUENCE_EVENT_CODE, int(k), int(cycle)]))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# points spread evenly over the unit disc (a sunflower spiral), for visibility estimates
_SPIRAL = np.stack([np.sqrt((np.arange(96) + 0.5) / 96) * np.cos(np.arange(96) * 2.39996323),
                    np.sqrt((np.arange(96) + 0.5) / 96) * np.sin(np.arange(96) * 2.39996323)], 1)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclass
class _Wave:
    """``amp * (sin(w f + phase) - sin(phase))``: 0 at frame 0, changes at most ``amp * w`` a frame."""

    amp: float = 0.0
    w: float = 0.0
    phase: float = 0.0

    @classmethod
    def draw(cls, rng: np.random.Generator, amp: float, period: tuple[float, float], rate_max: float) -> "_Wave":
        w = 2 * np.pi / rng.uniform(*period)
        phase = rng.uniform(0, 2 * np.pi)
        if amp > 0:
            w = min(w, rate_max / amp)
        return cls(float(amp), float(w), float(phase))

    def __call__(self, f: float) -> float:
        return self.amp * (np.sin(self.w * f + self.phase) - np.sin(self.phase))


@dataclass
class _Mover:
    """A moving object: its place ``centre`` (world), a path ``amp`` metres around it along ``axes``, and a
    turn about ``turn_axis`` (model frame) at ``turn_rate`` rad/frame."""

    slot: int
    R0: np.ndarray
    centre: np.ndarray
    axes: np.ndarray
    amp: float
    w: np.ndarray
    phase: np.ndarray
    turn_axis: np.ndarray
    turn_rate: float

    def pose(self, f: int) -> np.ndarray:
        s = np.sin(self.w * f + self.phase)
        T = np.eye(4)
        T[:3, 3] = self.centre + self.amp / np.sqrt(len(self.axes)) * (s @ self.axes)
        T[:3, :3] = self.R0 @ _axis_angle(self.turn_axis, self.turn_rate * f)
        return T


@dataclass
class _Pass:
    """An occluder panel passing in front of object ``slot`` over frames ``centre ± half``."""

    centre: int
    half: int
    slot: int
    frac: float
    e: np.ndarray  # direction of the pass in the camera's image plane (x, y)
    lengths: tuple[float, float]  # how far it starts before / ends after the object's line of sight (m)
    half_size: float
    R: np.ndarray  # orientation in the camera frame
    mesh: int
    tint: tuple[float, float, float]
    rest: float

    def active(self, f: int) -> bool:
        return abs(f - self.centre) <= self.half

    def offset(self, f: int) -> float:
        u = (f - self.centre) / self.half
        s = float(_smoothstep((abs(u) - self.rest) / (1 - self.rest)))
        return -self.lengths[0] * s if u < 0 else self.lengths[1] * s


@dataclass
class _Pan:
    """The view turns about the camera's ``axis`` (``"y"``: yaw, ``"x"``: pitch) by ``angle`` (rad), with a
    smoothstep ramp of ``ramp`` frames from ``start``, holds ``hold`` frames, and turns back."""

    start: int
    ramp: int
    hold: int
    axis: str
    angle: float
    slot: int

    @property
    def end(self) -> int:
        return self.start + 2 * self.ramp + self.hold

    def at(self, f: int) -> float:
        x = f - self.start
        if x <= 0 or f >= self.end:
            return 0.0
        if x < self.ramp:
            return self.angle * float(_smoothstep(x / self.ramp))
        if x <= self.ramp + self.hold:
            return self.angle
        return self.angle * float(_smoothstep((self.end - f) / self.ramp))


@dataclass
class _Cycle:
    start: int
    end: int
    occluder: _Pass | None
    pan: _Pan | None


@dataclass
class SequenceFrame:
    """One frame's state: the scene in the camera frame (the occluder panel in ``occluders``, an index into
    the panel meshes) and which events are on."""

    scene: Scene
    occluded: int | None = None  # slot of the object the occluder passes in front of
    panned_out: int | None = None  # slot of the object the pan takes out of the view


class SequencePlan:
    """Sequence ``k`` of a dataset: its world, its camera trajectory, movers and events.

    Args:
        cfg: the generator settings (``cfg.motion`` the magnitudes).
        k: the sequence number.
        models, pool: geometry of the annotated meshes and of the clutter shapes.
        backgrounds: the dataset's :class:`~mpf6d.render.backgrounds.BackgroundSource`.
        n_panels: number of occluder panel meshes to choose from.
    """

    def __init__(self, cfg: SynthConfig, k: int, models: list[Geometry], pool: list[Geometry], backgrounds,
                 n_panels: int) -> None:
        self.cfg, self.k, self.models, self.pool, self.n_panels = cfg, int(k), models, pool, n_panels
        m: SequenceMotion = cfg.motion
        self.motion = m
        rng = sequence_rng(cfg.seed, k)
        scene = sample_scene(rng, dataclasses.replace(cfg, occluder_prob=0.0), models, pool)
        self.backdrop_img = backgrounds.sample(rng)
        self.far_img = backgrounds.sample(rng)
        self.table = cfg.layout == "table"

        # the world layout (sample_scene gives it in its camera's frame)
        R0, t0 = scene.cam_R_w2c, scene.cam_t_w2c
        C2W = np.eye(4)
        C2W[:3, :3], C2W[:3, 3] = R0.T, -R0.T @ t0
        self.objects = [(o.index, C2W @ o.pose) for o in scene.objects]
        self.distractors = [(d.index, C2W @ d.pose, d.tint) for d in scene.distractors]
        self.backdrop = None if scene.backdrop is None else C2W @ scene.backdrop
        self.backdrop_uv_scale = scene.backdrop_uv_scale
        light = scene.lighting
        self.light_dir = R0.T @ np.asarray(light.direction, float)
        self.lighting = light

        # the orbit: centre, frame (e1, e2, up), start azimuth / elevation / distance
        eye0, f0 = -R0.T @ t0, R0[2]
        if self.table:
            heights = [models[i].height for i, _ in self.objects] or [0.05]
            anchor = np.array([0.0, 0.0, 0.5 * float(np.mean(heights))])
            self.up, self.e1, self.e2 = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        else:
            anchor = np.zeros(3)
            self.up = -R0[1]
            self.e1 = -f0
            self.e2 = np.cross(self.up, self.e1)
        self.c0 = eye0 + f0 * float((anchor - eye0) @ f0)
        rel = eye0 - self.c0
        self.d0 = float(np.linalg.norm(rel))
        self.az0 = float(np.arctan2(rel @ self.e2, rel @ self.e1))
        self.el0 = float(np.arcsin(np.clip(rel @ self.up / self.d0, -1, 1)))
        # the roll that makes frame 0 the sampled camera (whose view holds every object centre)
        R_level, _ = look_at(eye0, self.c0, self.up, 0.0)
        D = R0 @ R_level.T
        self.roll0 = float(np.arctan2(D[1, 0], D[0, 0]))

        deg = np.pi / 180
        lo, hi = cfg.distance
        a_d = rng.uniform(*m.distance_swing)
        a_d = max(0.0, min(a_d, (self.d0 - lo) / (2 * self.d0), (hi - self.d0) / (2 * self.d0)))
        self.dist = _Wave.draw(rng, a_d * self.d0, m.period, m.distance_step_max)
        a_el = rng.uniform(*m.elevation_swing) * deg
        if self.table:
            el_lo, el_hi = cfg.elevation[0] * deg, cfg.elevation[1] * deg
            a_el = max(0.0, min(a_el, (self.el0 - el_lo) / 2, (el_hi - self.el0) / 2))
        self.elev = _Wave.draw(rng, a_el, m.period, m.elevation_rate_max * deg)
        self.roll = _Wave.draw(rng, rng.uniform(*m.roll_swing) * deg, m.period, m.roll_rate_max * deg)
        wander_amp = rng.uniform(0, m.wander, 3)
        if self.table:
            wander_amp[2] *= 0.3
        self.wander = [_Wave.draw(rng, a, m.period, m.wander_step_max / np.sqrt(3)) for a in wander_amp]
        d_far = self.d0 + 2 * self.dist.amp
        speed = rng.uniform(*m.orbit_speed)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if self.table:
            self.az_rate = sign * min(speed / self.d0, m.azimuth_rate_max * deg)
            self.az_swing = None
            az_step = abs(self.az_rate)
        else:
            self.az_rate = 0.0
            self.az_swing = _Wave.draw(rng, rng.uniform(*m.float_azimuth_swing) * deg, m.period,
                                       min(speed / self.d0, m.azimuth_rate_max * deg))
            az_step = self.az_swing.amp * self.az_swing.w
        el_step = self.elev.amp * self.elev.w
        if d_far * (az_step + el_step) > m.orbit_step_max:  # the orbit's share of the eye's step
            scale = m.orbit_step_max / (d_far * (az_step + el_step))
            self.az_rate *= scale
            if self.az_swing is not None:
                self.az_swing.w *= scale
            self.elev.w *= scale

        self._drop_clutter_near_the_orbit(d_far)
        self.movers = self._draw_movers(rng)
        self._cycles: list[_Cycle] = []
        self._cycle_of(0)  # the first cycle may clear clutter out of its occluder's way: before any frame

    # -- the world --------------------------------------------------------------------------------------
    def _sphere(self, kind: str, j: int) -> float:
        if kind == "obj":
            return self.models[self.objects[j][0]].radius
        k, T, _ = self.distractors[j]
        return self.pool[k].radius * float(np.linalg.norm(T[:3, 0]))

    def _drop_clutter_near_the_orbit(self, d_far: float) -> None:
        """Leave out clutter shapes the eye could come close to anywhere on its orbit."""
        if self.table:
            az = np.linspace(0, 2 * np.pi, 181)
        else:
            az = self.az0 + np.linspace(-2, 2, 41) * self.az_swing.amp
        el = self.el0 + np.array([-2, 0, 2]) * self.elev.amp
        dists = np.array([self.d0 - 2 * self.dist.amp, self.d0, d_far])
        A, E, D = np.meshgrid(az, el, dists, indexing="ij")
        dirs = (np.cos(E) * np.cos(A))[..., None] * self.e1 + (np.cos(E) * np.sin(A))[..., None] * self.e2 \
            + np.sin(E)[..., None] * self.up
        eyes = (self.c0 + D[..., None] * dirs).reshape(-1, 3)
        keep = []
        for j, (k, T, tint) in enumerate(self.distractors):
            r = self._sphere("dis", j)
            if np.linalg.norm(eyes - T[:3, 3], axis=1).min() > r + EYE_CLEARANCE:
                keep.append((k, T, tint))
        self.distractors = keep

    def _draw_movers(self, rng: np.random.Generator) -> list[_Mover]:
        m = self.motion
        n_obj = len(self.objects)
        want = int(rng.integers(m.moving_objects[0], m.moving_objects[1] + 1)) if n_obj else 0
        order = rng.permutation(n_obj)
        # reach: (centre, radius) of every other object and clutter shape (movers: grown by their path)
        dims = slice(0, 2) if self.table else slice(0, 3)
        others = {("obj", j): (self.objects[j][1][:3, 3], self.models[self.objects[j][0]].radius_xy if self.table
                               else self._sphere("obj", j)) for j in range(n_obj)}
        for j, (k, T, _) in enumerate(self.distractors):
            r = self.pool[k].radius_xy * float(np.linalg.norm(T[:3, 0])) if self.table else self._sphere("dis", j)
            others[("dis", j)] = (T[:3, 3], r)
        movers = []
        for j in order:
            amp = rng.uniform(*m.object_amplitude)
            n_ax = 2 if self.table else 3
            w = np.array([2 * np.pi / rng.uniform(*m.period) for _ in range(n_ax)])
            phase = rng.uniform(0, 2 * np.pi, n_ax)
            if self.table:
                a = rng.uniform(0, 2 * np.pi)
                axes = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0]])
                turn_axis = np.array([0.0, 0.0, 1.0])
            else:
                axes = random_rotation(rng)
                turn_axis = rng.normal(0, 1, 3)
            turn = np.deg2rad(rng.uniform(0.3, 1.0) * m.object_turn_max) * (1 if rng.random() < 0.5 else -1)
            if len(movers) >= want:
                continue
            c, r = others[("obj", j)]

            def room(at: np.ndarray) -> float:
                return min((np.linalg.norm((at - q)[dims]) - r - rq for key, (q, rq) in others.items()
                            if key != ("obj", j)), default=np.inf) - MOVER_CLEARANCE

            if room(c) < amp:  # crowded: move the object to a free place near the others first
                reach = max([np.linalg.norm(q[dims]) for q, _ in others.values()] + [0.05])
                for _ in range(PLACEMENT_TRIES):
                    at = c.copy()
                    if self.table:
                        a, rad = rng.uniform(0, 2 * np.pi), reach * np.sqrt(rng.random())
                        at[:2] = rad * np.cos(a), rad * np.sin(a)
                    else:
                        d = rng.normal(0, 1, 3)
                        at = d / np.linalg.norm(d) * reach * rng.random() ** (1 / 3)
                    if room(at) >= amp:
                        c = at
                        break
            amp = min(amp, room(c))
            if amp < 0.5 * m.object_amplitude[0]:
                continue
            w = np.minimum(w, m.object_step_max / amp)
            T = self.objects[j][1].copy()
            T[:3, 3] = c
            self.objects[j] = (self.objects[j][0], T)
            movers.append(_Mover(int(j), T[:3, :3].copy(), T[:3, 3].copy(), axes, float(amp), w, phase, turn_axis,
                                 float(turn)))
            others[("obj", j)] = (c, r + amp)
        return movers

    def object_pose(self, slot: int, f: int) -> np.ndarray:
        """Model → world pose of object ``slot`` at frame ``f``."""
        for mv in self.movers:
            if mv.slot == slot:
                return mv.pose(f)
        return self.objects[slot][1]

    # -- the camera ---------------------------------------------------------------------------------------
    def base_camera(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """World → camera (R, t) of frame ``f`` without the pans."""
        c = self.c0 + np.array([w(f) for w in self.wander])
        az = self.az0 + (self.az_rate * f if self.az_swing is None else self.az_swing(f))
        el = self.el0 + self.elev(f)
        d = self.d0 + self.dist(f)
        direction = np.cos(el) * np.cos(az) * self.e1 + np.cos(el) * np.sin(az) * self.e2 + np.sin(el) * self.up
        eye = c + d * direction
        R, t = look_at(eye, c, self.up, self.roll0 + self.roll(f))
        return R, t

    def camera(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """World → camera (R, t) of frame ``f``."""
        R, t = self.base_camera(f)
        pan = self._pan_at(f)
        if pan is not None and pan[1] != 0.0:
            Rp = _rot_y(pan[1]) if pan[0] == "y" else _rot_x(pan[1])
            R, t = Rp @ R, Rp @ t
        return R, t

    # -- events ---------------------------------------------------------------------------------------------
    def _cycle_of(self, f: int) -> _Cycle:
        while not self._cycles or self._cycles[-1].end <= f:
            c = len(self._cycles)
            self._cycles.append(self._plan_cycle(c, self._cycles[-1].end if self._cycles else 0))
        return next(cy for cy in self._cycles if cy.start <= f < cy.end)

    def _pan_at(self, f: int) -> tuple[str, float] | None:
        pan = self._cycle_of(f).pan
        return None if pan is None else (pan.axis, pan.at(f))

    def _in_camera(self, slot: int, f: int, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return R @ self.object_pose(slot, f)[:3, 3] + t

    def _plan_cycle(self, c: int, start: int) -> _Cycle:
        m = self.motion
        rng = _cycle_rng(self.cfg.seed, self.k, c)
        half = int(rng.integers(m.occluder_half[0], m.occluder_half[1] + 1))
        centre = start + half + 1 + int(rng.integers(0, 4))
        occ = self._plan_pass(rng, centre, half)
        pan_start = centre + half + 1 + int(rng.integers(0, 3))
        pan = self._plan_pan(rng, pan_start)
        end = (pan.end if pan is not None else pan_start) + int(rng.integers(m.quiet[0], m.quiet[1] + 1))
        return _Cycle(start, end, occ, pan)

    def _plan_pass(self, rng: np.random.Generator, centre: int, half: int) -> _Pass | None:
        m, cam = self.motion, self.cfg.camera
        frac0 = rng.uniform(*m.occluder_depth)
        tilt = np.deg2rad(rng.uniform(-15, 15))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        spin = _axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
        lean = _axis_angle(np.append(rng.normal(0, 1, 2), 0.0), np.deg2rad(rng.uniform(0, 15)))
        mesh = int(rng.integers(max(self.n_panels, 1)))
        tint = tuple(float(x) for x in rng.uniform(0.6, 1.0, 3))
        if not self.objects:
            return None
        R, t = self.base_camera(centre)
        # the objects whose centre is in the image, the most visible before and after the pass first
        cands = []
        for slot in range(len(self.objects)):
            p = self._in_camera(slot, centre, R, t)
            if p[2] <= 0.1:
                continue
            u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
            if 0 <= u < cam.width and 0 <= v < cam.height:
                share = min(self._visible_share(slot, centre - half - 1), self._visible_share(slot, centre + half + 1))
                cands.append((-round(share, 1), float(p[2]), slot))
        if self.table:  # along the world horizontal (as seen at the pass centre), tilted
            up_c = R @ self.up
            e0 = np.array([up_c[1], -up_c[0]])
            e0 = e0 / max(np.linalg.norm(e0), 1e-9)
        else:
            e0 = np.array([1.0, 0.0])
        fallback = None
        for _, _, slot in sorted(cands):
            ps, hits = self._fit_pass(slot, centre, half, R, t, frac0, tilt, sign, e0)
            if ps is not None and not hits:
                fallback = (ps, hits)
                break
            if ps is not None and fallback is None and all(kind == "dis" for kind, _ in hits):
                fallback = (ps, hits)
        if fallback is None:
            return None
        ps, hits = fallback
        if hits:
            if self._cycles:  # the world is fixed once frames exist: only the first cycle may clear the way
                return None
            drop = {j for _, j in hits}  # clutter in the panel's way
            self.distractors = [d for j, d in enumerate(self.distractors) if j not in drop]
        ps.R, ps.mesh, ps.tint = spin @ lean, mesh, tint
        return ps

    def _fit_pass(self, slot: int, centre: int, half: int, R: np.ndarray, t: np.ndarray, frac0: float, tilt: float,
                  sign: float, e0: np.ndarray) -> tuple[_Pass | None, list]:
        """A pass of the panel in front of object ``slot`` that covers it, and what it meets (nothing, or
        the clutter shapes of the least crowded way); (None, []) when none."""
        cam = self.cfg.camera
        r = self.models[self.objects[slot][0]].radius
        p = self._in_camera(slot, centre, R, t)
        z_o = float(np.linalg.norm(p))
        if z_o <= r * 1.05:
            return None, []
        # the panel's half size grows with its depth: s = kappa z_p (its object's shadow, and 2 pixels)
        kappa = OCCLUDER_COVER * r / np.sqrt(z_o ** 2 - r ** 2) + 2.0 / min(cam.fx, cam.fy)
        if kappa * np.sqrt(2) >= 1:
            return None, []
        lo = OCCLUDER_NEAR / (1 - kappa * np.sqrt(2)) / p[2]  # its nearest point past OCCLUDER_NEAR
        hi = (p[2] - r) / (1 + kappa * np.sqrt(2)) / p[2]  # its farthest in front of the object
        if lo > hi:
            return None, []
        best = (None, [])
        options = []
        for frac in (float(np.clip(frac0, lo, hi)), 0.5 * (lo + hi), lo):
            for a in (tilt, 0.0, np.pi / 4, -np.pi / 4, np.pi / 2):  # along the horizontal first
                c_, s_ = np.cos(a), np.sin(a)
                options.append((frac, sign * np.array([c_ * e0[0] - s_ * e0[1], s_ * e0[0] + c_ * e0[1]])))
        for frac, e in options:
            z_p = frac * p[2]
            s = kappa * z_p
            q = frac * p
            lengths = []
            for direction in (-e, e):
                lim = []
                for ax, (size, f_, c_) in enumerate(((cam.width, cam.fx, cam.cx), (cam.height, cam.fy, cam.cy))):
                    if abs(direction[ax]) < 1e-9:
                        continue
                    edge = ((size - 0.5 - c_) if direction[ax] > 0 else (-0.5 - c_)) * z_p / f_
                    lim.append(max(0.0, (edge - q[ax]) / direction[ax]))
                lengths.append(min(lim) + s * np.sqrt(2) + OCCLUDER_SLACK)
            ps = _Pass(centre, half, slot, float(frac), e, (lengths[0], lengths[1]), float(s), np.eye(3), 0,
                       (1.0, 1.0, 1.0), float(self.motion.occluder_rest))
            for _ in range(8):  # out of the image at both ends, however the camera moved meanwhile
                grow = [self._panel_in_view(ps, centre - half), self._panel_in_view(ps, centre + half)]
                if not any(grow):
                    break
                ps.lengths = tuple(L * (1.3 if g else 1.0) for L, g in zip(ps.lengths, grow))
            hits = self._panel_hits(ps)
            if not hits:
                return ps, []
            if all(kind == "dis" for kind, _ in hits) and (best[0] is None or len(hits) < len(best[1])):
                best = (ps, hits)
        return best

    def _panel_camera_pose(self, ps: _Pass, f: int, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        p = self._in_camera(ps.slot, f, R, t)
        T = np.eye(4)
        T[:3, :3] = ps.R * (2 * ps.half_size)
        T[:3, 3] = ps.frac * p + ps.offset(f) * np.append(ps.e, 0.0)
        return T

    def _panel_in_view(self, ps: _Pass, f: int) -> bool:
        cam = self.cfg.camera
        R, t = self.base_camera(f)
        c = self._panel_camera_pose(ps, f, R, t)[:3, 3]
        r = ps.half_size * np.sqrt(2)
        if c[2] + r <= 0:
            return False
        z = max(c[2] - r, 1e-3)  # conservative: the sphere's nearest depth
        u0, u1 = cam.fx * (c[0] - r) / z + cam.cx, cam.fx * (c[0] + r) / z + cam.cx
        v0, v1 = cam.fy * (c[1] - r) / z + cam.cy, cam.fy * (c[1] + r) / z + cam.cy
        if c[2] - r <= 0:
            return True
        return u1 >= -0.5 and u0 <= cam.width - 0.5 and v1 >= -0.5 and v0 <= cam.height - 0.5

    def _panel_hits(self, ps: _Pass) -> list[tuple[str, int]]:
        """What the panel's bounding sphere meets during the pass: ``("obj", slot)``, ``("dis", j)`` (a
        clutter shape) or ``("table", 0)``."""
        r = ps.half_size * np.sqrt(2)
        hits = set()
        for f in range(ps.centre - ps.half, ps.centre + ps.half + 1):
            R, t = self.base_camera(f)
            c = R.T @ (self._panel_camera_pose(ps, f, R, t)[:3, 3] - t)
            if self.table and c[2] < r:
                hits.add(("table", 0))
            for slot in range(len(self.objects)):
                if np.linalg.norm(c - self.object_pose(slot, f)[:3, 3]) < r + self._sphere("obj", slot):
                    hits.add(("obj", slot))
            for j, (_, T, _) in enumerate(self.distractors):
                if np.linalg.norm(c - T[:3, 3]) < r + self._sphere("dis", j):
                    hits.add(("dis", j))
        return sorted(hits)

    def _visible_share(self, slot: int, f: int) -> float:
        """A rough visible fraction of object ``slot`` at frame ``f`` (no pans): the share of its bounding
        sphere's image disc inside the image and outside the discs of everything nearer."""
        cam = self.cfg.camera
        R, t = self.base_camera(f)

        def disc(centre_w: np.ndarray, r: float):
            c = R @ centre_w + t
            if c[2] <= r + 1e-3:
                return None
            return cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy, cam.fx * r / c[2], c[2]

        me = disc(self.object_pose(slot, f)[:3, 3], self._sphere("obj", slot))
        if me is None:
            return 0.0
        u, v, rho, z = me
        pts = np.stack([u + rho * _SPIRAL[:, 0], v + rho * _SPIRAL[:, 1]], 1)
        ok = (pts[:, 0] >= 0) & (pts[:, 0] < cam.width) & (pts[:, 1] >= 0) & (pts[:, 1] < cam.height)
        others = [disc(self.object_pose(j, f)[:3, 3], self._sphere("obj", j)) for j in range(len(self.objects))
                  if j != slot]
        others += [disc(T[:3, 3], self._sphere("dis", j)) for j, (_, T, _) in enumerate(self.distractors)]
        for o in others:
            if o is not None and o[3] < z:
                ok &= np.hypot(pts[:, 0] - o[0], pts[:, 1] - o[1]) > o[2]
        return float(ok.mean())

    def _centre_in_view(self, slot: int, f: int) -> bool:
        """Whether object ``slot``'s centre projects into the image (``VIEW_MARGIN`` inside) at frame ``f``
        without the pans."""
        cam = self.cfg.camera
        R, t = self.base_camera(f)
        x, y, z = self._in_camera(slot, f, R, t)
        if z <= 0.1:
            return False
        u, v = cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy
        mu, mv = VIEW_MARGIN * cam.width, VIEW_MARGIN * cam.height
        return bool(mu <= u <= cam.width - 1 - mu and mv <= v <= cam.height - 1 - mv)

    def _needed_pan(self, slot: int, frames: range) -> list[tuple[float, str, float]]:
        """For each way of turning (axis ``"y"`` yaw / ``"x"`` pitch, sign): the angle (rad) that holds object
        ``slot``'s bounding sphere wholly outside the image over ``frames`` (inf when none can)."""
        cam = self.cfg.camera
        r = self.models[self.objects[slot][0]].radius
        right, left = np.arctan((cam.width - 0.5 - cam.cx) / cam.fx), np.arctan((cam.cx + 0.5) / cam.fx)
        bottom, top = np.arctan((cam.height - 0.5 - cam.cy) / cam.fy), np.arctan((cam.cy + 0.5) / cam.fy)
        need = {("y", 1.0): 0.0, ("y", -1.0): 0.0, ("x", 1.0): 0.0, ("x", -1.0): 0.0}
        for f in frames:
            R, t = self.base_camera(f)
            x, y, z = self._in_camera(slot, f, R, t)
            for axis, a in (("y", x), ("x", y)):
                dist = np.hypot(a, z)  # the sphere seen in the plane of the turn
                if dist <= r or z <= 0:
                    need[(axis, 1.0)] = need[(axis, -1.0)] = np.inf
                    continue
                ang, rho = np.arctan2(a, z), np.arcsin(r / dist)
                if axis == "y":  # yaw by +β moves the angle by +β: out on the right, or by −β: out on the left
                    plus, minus = right - ang + rho, left + ang + rho
                else:  # pitch by +γ moves it by −γ: out at the top, or by −γ: out at the bottom
                    plus, minus = top + ang + rho, bottom - ang + rho
                need[(axis, 1.0)] = max(need[(axis, 1.0)], plus)
                need[(axis, -1.0)] = max(need[(axis, -1.0)], minus)
        return [(v, axis, sgn) for (axis, sgn), v in need.items()]

    def _plan_pan(self, rng: np.random.Generator, start: int) -> _Pan | None:
        m = self.motion
        hold = int(rng.integers(m.pan_hold[0], m.pan_hold[1] + 1))
        if not self.objects:
            return None
        margin, cap, rate = np.deg2rad(PAN_MARGIN_DEG), np.deg2rad(m.pan_max), np.deg2rad(m.pan_rate_max)
        ramp = 10
        for _ in range(8):  # the hold window depends on the angle through the ramp: iterate to a fixed point
            frames = range(start + ramp, start + ramp + hold + 1)
            # an object in the view before the pan and after it (so that it leaves and comes back)
            end = start + 2 * ramp + hold
            share = {j: min(self._visible_share(j, start), self._visible_share(j, end))
                     for j in range(len(self.objects)) if self._centre_in_view(j, start) and self._centre_in_view(j, end)}
            best = max(share.values(), default=0.0)
            slots = [j for j, v in share.items() if v >= min(0.7, best)]  # well visible before and after
            slots = slots or [j for j in range(len(self.objects)) if self._centre_in_view(j, start)]
            slots = slots or list(range(len(self.objects)))
            n, axis, sgn, slot = min(((n, axis, sgn, slot) for slot in slots
                                      for n, axis, sgn in self._needed_pan(slot, frames)), key=lambda o: o[0])
            if not np.isfinite(n):
                return None
            angle = min(n + margin, cap)
            need = max(2, int(np.ceil(1.5 * angle / rate)))  # smoothstep: peak rate 1.5 angle / ramp
            if need == ramp:
                break
            ramp = need
        ramp = max(ramp, need)
        return _Pan(start, ramp, hold, axis, float(sgn * angle), int(slot))

    # -- a frame --------------------------------------------------------------------------------------------
    def frame(self, f: int) -> SequenceFrame:
        """The scene of frame ``f`` in its camera's frame."""
        R, t = self.camera(f)
        W2C = np.eye(4)
        W2C[:3, :3], W2C[:3, 3] = R, t
        lt = self.lighting
        scene = Scene([Placed(i, W2C @ self.object_pose(slot, f)) for slot, (i, _) in enumerate(self.objects)],
                      [Placed(k, W2C @ T, tint) for k, T, tint in self.distractors],
                      None if self.backdrop is None else W2C @ self.backdrop, self.backdrop_uv_scale, R, t,
                      Lighting(tuple(R @ self.light_dir), lt.color, lt.ambient, lt.specular, lt.shininess))
        cycle = self._cycle_of(f)
        out = SequenceFrame(scene)
        ps = cycle.occluder
        if ps is not None and ps.active(f):
            Rb, tb = self.base_camera(f)  # no pan during a pass
            scene.occluders.append(Placed(ps.mesh, self._panel_camera_pose(ps, f, Rb, tb), ps.tint))
            out.occluded = ps.slot
        if cycle.pan is not None and cycle.pan.at(f) != 0.0:
            out.panned_out = cycle.pan.slot
        return out

    def events(self, length: int) -> list[dict]:
        """The events of the first ``length`` frames (for documentation and tests)."""
        out = []
        self._cycle_of(max(length - 1, 0))
        for cy in self._cycles:
            if cy.start >= length:
                break
            if cy.occluder is not None:
                occ = cy.occluder
                out.append({"kind": "occluder", "slot": occ.slot, "frames": (occ.centre - occ.half, occ.centre + occ.half)})
            if cy.pan is not None:
                out.append({"kind": "pan", "slot": cy.pan.slot, "frames": (cy.pan.start, cy.pan.end),
                            "degrees": float(np.rad2deg(cy.pan.angle)), "axis": cy.pan.axis})
        return out

    # -- the far background -------------------------------------------------------------------------------
    def far_background(self, R: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The far background ``(H, W, 3)`` where ``mask`` is set (0 elsewhere): the far image tiled
        (mirrored) over world directions, about one tile per horizontal field of view."""
        import cv2

        cam = self.cfg.camera
        img = self.far_img
        size = img.shape[1]
        out = np.zeros((cam.height, cam.width, 3), np.uint8)
        v, u = np.nonzero(mask)
        if len(u) == 0:
            return out
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(u))], 1) @ R  # world
        x, y, z = rays @ self.e1, rays @ self.e2, rays @ self.up
        lon, lat = np.arctan2(y, x), np.arctan2(z, np.hypot(x, y))
        fov = 2 * np.arctan(cam.width / (2 * cam.fx))
        tiles = max(1, int(round(np.pi / fov)))  # a mirrored pair of tiles per π / tiles: seamless at ±π
        scale = size * tiles / np.pi  # texels per radian
        def mirror(c):
            c = np.mod(c, 2 * size)
            return np.where(c >= size, 2 * size - c, c).clip(0, size - 1)
        # remap takes maps of at most 32767 columns: rows of 1024 lookups
        n = len(u)
        rows = (n + 1023) // 1024
        mu = np.zeros(rows * 1024, np.float32)
        mv = np.zeros(rows * 1024, np.float32)
        mu[:n], mv[:n] = mirror(lon * scale), mirror(lat * scale + size / 2)
        looked = cv2.remap(img, mu.reshape(rows, 1024), mv.reshape(rows, 1024), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        out[v, u] = looked.reshape(-1, 3)[:n]
        return out
