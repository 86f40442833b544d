"""Headless rendering and synthetic data: the moderngl/EGL renderer, the embedded default objects and
the BOP-format generator behind ``mpf6d synth``.

    from mpf6d.render import SynthConfig, synthesize
    synthesize("default", "data/synth", SynthConfig(train_frames=2000, test_frames=200))
    synthesize("default", "data/seq", SynthConfig(train_frames=0, test_frames=0, sequences=10, sequence_length=100))

OpenGL is only loaded when a renderer is created, so importing this package is cheap.
"""
from mpf6d.render.config import Camera, DepthNoise, SequenceMotion, SynthConfig
from mpf6d.render.default_objects import default_object_names, default_objects, write_default_models
from mpf6d.render.synth import SynthSummary, load_models, synthesize

__all__ = ["Camera", "DepthNoise", "SequenceMotion", "SynthConfig", "SynthSummary", "default_object_names",
           "default_objects", "load_models", "synthesize", "write_default_models"]
