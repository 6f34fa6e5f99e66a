"""clar_rl: correct, fast point-cloud observations for robot manipulation, and CLAR pre-training."""

__version__ = "0.1.0"
