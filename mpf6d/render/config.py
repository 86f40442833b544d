"""Settings of the synthetic data generator (``mpf6d synth``): camera, scene layout, sensor model.

Lengths in metres, angles in degrees. Every field that changes the rendered pixels is part of the
dataset's identity (see :func:`SynthConfig.identity`), so that re-running into an existing folder can
tell a resume from a different dataset.
"""
from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field

import numpy as np

from mpf6d.errors import ConfigError

# Published intrinsics of the two standard datasets (640×480).
CAMERA_PRESETS: dict[str, tuple[float, float, float, float, int, int]] = {
    "linemod": (572.4114, 573.57043, 325.2611, 242.04899, 640, 480),
    "ycbv": (1066.778, 1067.487, 312.9869, 241.3109, 640, 480),
}


@dataclass
class Camera:
    """Pinhole intrinsics in pixels and the image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` float64 intrinsics."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def parse(cls, spec: str) -> "Camera":
        """``linemod``, ``ycbv`` or ``fx,fy,cx,cy,width,height``."""
        if spec in CAMERA_PRESETS:
            return cls(*CAMERA_PRESETS[spec])
        parts = spec.split(",")
        try:
            if len(parts) != 6:
                raise ValueError
            fx, fy, cx, cy = (float(p) for p in parts[:4])
            w, h = int(parts[4]), int(parts[5])
        except ValueError:
            raise ConfigError(f"camera {spec!r}: expected linemod, ycbv or fx,fy,cx,cy,width,height") from None
        if min(fx, fy) <= 0 or w < 8 or h < 8:
            raise ConfigError(f"camera {spec!r}: focal lengths must be > 0 and the image at least 8×8 pixels")
        return cls(fx, fy, cx, cy, w, h)


@dataclass
class DepthNoise:
    """Depth sensor model (structured-light/ToF-like), applied to the exact rendered depth.

    Attributes:
        enabled: False writes the exact depth (quantised only to the stored ``depth_scale``).
        sigma_base: z-independent noise std, metres.
        sigma_z2: noise std growing with z²: ``sigma = sigma_base + sigma_z2 * z**2`` (m⁻¹).
        disparity_step: quantisation of inverse depth, m⁻¹ (depth steps of ``disparity_step * z**2``).
        edge_threshold: a depth jump (m) inside a 3×3 window that makes a pixel a depth edge.
        edge_dropout: probability for an edge pixel to have no depth.
        dark_dropout: probability for a dark pixel (luma below ``dark_threshold``) to have no depth (0 = off).
        dark_threshold: luma (0–255) under which a pixel counts as dark.
        specular_dropout: probability for a saturated pixel (a specular highlight, luma at or above
            ``specular_threshold``) to have no depth (0 = off).
        specular_threshold: luma (0–255) from which a pixel counts as a highlight.
    """

    enabled: bool = True
    sigma_base: float = 0.0005
    sigma_z2: float = 0.0015
    disparity_step: float = 0.0025
    edge_threshold: float = 0.02
    edge_dropout: float = 0.5
    dark_dropout: float = 0.0
    dark_threshold: int = 25
    specular_dropout: float = 0.0
    specular_threshold: int = 250

    @classmethod
    def parse(cls, spec: str, dark_dropout: float = 0.0, specular_dropout: float = 0.0) -> "DepthNoise":
        """``none``, ``kinect`` (the defaults) or a number: ``sigma_z2`` in m⁻¹ with the other defaults."""
        for name, p in (("--dark-dropout", dark_dropout), ("--specular-dropout", specular_dropout)):
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"{name} {p}: a probability in [0, 1]")
        if spec == "none":
            return cls(enabled=False, dark_dropout=dark_dropout, specular_dropout=specular_dropout)
        if spec == "kinect":
            return cls(dark_dropout=dark_dropout, specular_dropout=specular_dropout)
        try:
            k = float(spec)
        except ValueError:
            raise ConfigError(f"--depth-noise {spec!r}: expected none, kinect or a number (sigma per z², 1/m)") from None
        if k < 0:
            raise ConfigError(f"--depth-noise {spec!r}: must be >= 0")
        return cls(sigma_z2=k, dark_dropout=dark_dropout, specular_dropout=specular_dropout)


@dataclass
class SequenceMotion:
    """How the camera, the objects and the events of a sequence (``mpf6d synth --sequences``) move, per
    frame of a 30 frames/s stream (see :mod:`mpf6d.render.sequence`). Ranges ``(min, max)`` are drawn once
    per sequence (or per event cycle); the ``*_max`` values cap the per-frame change. Lengths in metres,
    angles in degrees, periods in frames.

    Camera: the eye orbits the scene centre (azimuth advancing in the ``table`` layout, swinging back and
    forth in ``float``, whose backdrop must stay behind the objects), elevation, distance and roll vary as
    sinusoids of random phase, and the orbit centre wanders. Per frame the eye moves at most
    ``wander_step_max + distance_step_max + orbit_step_max`` (:attr:`camera_step_bound`, 2 cm) and the
    view turns at most ``azimuth_rate_max + elevation_rate_max + roll_rate_max + pan_rate_max``
    (:attr:`camera_turn_bound`, 3°).

    Attributes:
        orbit_speed: speed of the eye along the orbit, m/frame.
        orbit_step_max: cap of the eye's per-frame move from azimuth and elevation together, m.
        azimuth_rate_max: cap of the per-frame azimuth change, degrees.
        float_azimuth_swing: amplitude of the azimuth swing in the ``float`` layout, degrees.
        elevation_swing, elevation_rate_max: amplitude of the elevation sinusoid, its per-frame cap.
        distance_swing, distance_step_max: amplitude of the distance sinusoid (a fraction of the
            distance), its per-frame cap in metres.
        roll_swing, roll_rate_max: amplitude of the roll sinusoid, its per-frame cap.
        wander, wander_step_max: amplitude of the orbit centre's wander per axis (m), its per-frame cap.
        period: periods of the sinusoids, frames.
        moving_objects: how many objects move (as many as fit without touching another object).
        object_amplitude: how far a moving object strays from its place, m.
        object_step_max, object_turn_max: per-frame caps of a moving object's move (m) and turn (degrees).
        pan_rate_max: per-frame cap of the pan that takes an object out of the view, degrees.
        pan_max: the largest such pan, degrees.
        pan_hold: frames the object stays out of the view.
        occluder_half: half the frames an occluder's pass takes (it rests in front of its object for
            ``occluder_rest`` of them).
        occluder_rest: the share of the pass the occluder rests in front of its object.
        occluder_depth: where the occluder passes, as a fraction of its object's depth.
        quiet: frames without an event at the end of each event cycle.
    """

    orbit_speed: tuple[float, float] = (0.003, 0.010)
    orbit_step_max: float = 0.015
    azimuth_rate_max: float = 0.4
    float_azimuth_swing: tuple[float, float] = (15.0, 35.0)
    elevation_swing: tuple[float, float] = (3.0, 10.0)
    elevation_rate_max: float = 0.2
    distance_swing: tuple[float, float] = (0.03, 0.10)
    distance_step_max: float = 0.004
    roll_swing: tuple[float, float] = (2.0, 6.0)
    roll_rate_max: float = 0.2
    wander: float = 0.01
    wander_step_max: float = 0.001
    period: tuple[float, float] = (90.0, 240.0)
    moving_objects: tuple[int, int] = (1, 2)
    object_amplitude: tuple[float, float] = (0.02, 0.05)
    object_step_max: float = 0.006
    object_turn_max: float = 1.5
    pan_rate_max: float = 2.2
    pan_max: float = 50.0
    pan_hold: tuple[int, int] = (4, 8)
    occluder_half: tuple[int, int] = (8, 10)
    occluder_rest: float = 0.35
    occluder_depth: tuple[float, float] = (0.25, 0.4)
    quiet: tuple[int, int] = (5, 20)

    @property
    def camera_step_bound(self) -> float:
        """The most the eye moves in one frame, m."""
        return self.wander_step_max + self.distance_step_max + self.orbit_step_max

    @property
    def camera_turn_bound(self) -> float:
        """The most the view turns in one frame, degrees."""
        return self.azimuth_rate_max + self.elevation_rate_max + self.roll_rate_max + self.pan_rate_max

    def validate(self) -> None:
        for name in ("orbit_speed", "float_azimuth_swing", "elevation_swing", "distance_swing", "roll_swing",
                     "period", "moving_objects", "object_amplitude", "pan_hold", "occluder_half",
                     "occluder_depth", "quiet"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"sequence motion {name} {lo}-{hi}: need 0 <= min <= max")
        if self.period[0] <= 0 or self.occluder_half[0] < 2 or not 0 < self.occluder_depth[1] < 1:
            raise ConfigError("sequence motion: periods > 0, occluder_half >= 2 frames, occluder_depth in (0, 1)")
        if not 0 <= self.occluder_rest < 1 or self.distance_swing[1] >= 0.5:
            raise ConfigError("sequence motion: occluder_rest in [0, 1), distance_swing below 0.5")
        for name in ("orbit_step_max", "azimuth_rate_max", "elevation_rate_max", "distance_step_max",
                     "roll_rate_max", "wander", "wander_step_max", "object_step_max", "object_turn_max",
                     "pan_rate_max", "pan_max"):
            if getattr(self, name) < 0:
                raise ConfigError(f"sequence motion {name} {getattr(self, name)}: must be >= 0")
        if self.pan_rate_max <= 0:
            raise ConfigError("sequence motion pan_rate_max: must be > 0")


@dataclass
class SynthConfig:
    """What to render.

    Attributes:
        camera: intrinsics and image size.
        train_frames, test_frames: number of frames per split (test frames use another seed stream).
        seed: the master seed; frame (split, i) is rendered from a seed derived from (seed, split, i).
        objects_per_frame: (min, max) target objects per frame, each object at most once per frame.
        distractors: (min, max) distractor shapes per frame (clutter that is not annotated).
        distance: (min, max) camera distance to the scene centre, metres.
        elevation: (min, max) camera elevation above the table plane, degrees (``float`` layout: any
            value in [-90, 90]).
        layout: ``table`` (objects stand upright with random yaw on a textured plane, camera above,
            LineMOD-like) or ``float`` (uniformly random rotations in free space, a backdrop behind).
        occluder_prob: probability of an extra distractor floating between camera and objects.
        depth_noise: the sensor model.
        depth_scale: BOP ``depth_scale`` of the written depth PNGs: mm per stored unit.
        rgb_noise: maximum std of the Gaussian pixel noise added to colours (0–255 scale).
        frames_per_scene: frames per BOP scene folder.
        backgrounds: folder of background images, ``"skimage"`` (scikit-image's bundled photographs), or
            None for procedural textures.
        background_photo_share: with ``backgrounds``, the probability that a background is one of its
            images rather than a procedural texture.
        png_compression: zlib level of the written PNGs (low is fast; the files are larger).
        sequences: 0 for a test split of still frames (``test_frames`` of them); N > 0 makes the test split
            N sequences (BOP scene k = sequence k) of ``sequence_length`` frames each, in time order, and
            then ``test_frames`` must be 0 (see :mod:`mpf6d.render.sequence`).
        sequence_length: frames per sequence.
        motion: how a sequence moves (:class:`SequenceMotion`).
    """

    camera: Camera = field(default_factory=lambda: Camera(*CAMERA_PRESETS["linemod"]))
    train_frames: int = 1000
    test_frames: int = 100
    seed: int = 0
    objects_per_frame: tuple[int, int] = (3, 6)
    distractors: tuple[int, int] = (2, 5)
    distance: tuple[float, float] = (0.5, 1.2)
    elevation: tuple[float, float] = (15.0, 80.0)
    layout: str = "table"
    occluder_prob: float = 0.3
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    depth_scale: float = 0.1
    rgb_noise: float = 3.0
    frames_per_scene: int = 1000
    backgrounds: str | None = None
    background_photo_share: float = 1.0
    png_compression: int = 1
    sequences: int = 0
    sequence_length: int = 100
    motion: SequenceMotion = field(default_factory=SequenceMotion)

    def validate(self) -> None:
        """Raise ConfigError on impossible settings."""
        if int(self.sequences) != self.sequences or self.sequences < 0:
            raise ConfigError(f"--sequences {self.sequences}: must be a whole number >= 0")
        if self.sequences and (int(self.sequence_length) != self.sequence_length or self.sequence_length < 1):
            raise ConfigError(f"--sequence-length {self.sequence_length}: must be a whole number >= 1")
        if self.sequences and self.test_frames:
            raise ConfigError(f"--test-frames {self.test_frames} with --sequences {self.sequences}: with sequences "
                              "the test split holds them (sequences × sequence length frames); leave out "
                              "--test-frames (in Python: test_frames=0)")
        if self.sequences:
            self.motion.validate()
        if self.train_frames < 0 or self.test_frames < 0 or (
                self.train_frames + self.test_frames == 0 and not self.sequences):
            raise ConfigError(f"nothing to render: --train-frames {self.train_frames} --test-frames "
                              f"{self.test_frames} (need at least one frame)")
        lo, hi = self.objects_per_frame
        if lo < 1 or hi < lo:
            raise ConfigError(f"--objects-per-frame {lo}-{hi}: need 1 <= min <= max")
        lo, hi = self.distractors
        if lo < 0 or hi < lo:
            raise ConfigError(f"--distractors {lo}-{hi}: need 0 <= min <= max")
        lo, hi = self.distance
        if lo <= 0.1 or hi < lo:
            raise ConfigError(f"--distance {lo}-{hi}: need 0.1 < min <= max (metres)")
        lo, hi = self.elevation
        if not -90 <= lo <= hi <= 90:
            raise ConfigError(f"--elevation {lo}-{hi}: need -90 <= min <= max <= 90 (degrees)")
        if self.layout not in ("table", "float"):
            raise ConfigError(f"--layout {self.layout!r}: expected table or float")
        if self.layout == "table" and lo < 1:
            raise ConfigError(f"--elevation {lo}-{hi}: the table layout needs the camera above the table (min >= 1)")
        if not 0.0 <= self.occluder_prob <= 1.0:
            raise ConfigError(f"--occluders {self.occluder_prob}: a probability in [0, 1]")
        if self.rgb_noise < 0:
            raise ConfigError(f"rgb_noise {self.rgb_noise}: must be >= 0")
        if self.depth_scale <= 0:
            raise ConfigError(f"--depth-scale {self.depth_scale}: must be > 0")
        if not 0.0 <= self.background_photo_share <= 1.0:
            raise ConfigError(f"--photo-share {self.background_photo_share}: a probability in [0, 1]")
        if self.frames_per_scene < 1:
            raise ConfigError(f"--frames-per-scene {self.frames_per_scene}: must be >= 1")
        if not 0 <= self.png_compression <= 9:
            raise ConfigError(f"--png-compression {self.png_compression}: expected 0..9")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ConfigError(f"--seed {self.seed}: must be a whole number >= 0")

    def identity(self) -> dict:
        """Settings that define the dataset's content (frame and sequence counts excluded: a dataset may
        grow). A dataset whose test split holds sequences has ``sequence_length`` and ``motion`` in it, so
        a rerun with other sequence settings, or with still test frames, is refused."""
        d = asdict(self)
        d.pop("train_frames")
        d.pop("test_frames")
        d.pop("png_compression")  # same pixels, other file sizes
        if self.backgrounds is None:  # no images to share: datasets rendered before the field keep their identity
            d.pop("background_photo_share")
        d.pop("sequences")  # a count, like the frame counts: more sequences extend the dataset
        if not self.sequences:  # still frames: the identity they had before sequences existed
            d.pop("sequence_length")
            d.pop("motion")
        return d


def parse_range(text: str, kind: type, name: str) -> tuple:
    """``"3-6"`` or ``"4"`` → (3, 6) / (4, 4), numbers of ``kind`` (int or float); ``"-30:60"`` for negatives."""
    m = re.fullmatch(r"\s*(-?[0-9.eE+]+)\s*(?:[-:]\s*(-?[0-9.eE+]+))?\s*", text)
    try:
        if m is None:
            raise ValueError
        lo = kind(m.group(1))
        hi = kind(m.group(2)) if m.group(2) is not None else lo
    except ValueError:
        raise ConfigError(f"{name} {text!r}: expected a number or a range like 3-6") from None
    return (lo, hi)
