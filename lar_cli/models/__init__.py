"""The neural network of the active recognition system: its modules and the composed model."""

from lar_cli.models.parts import Actor, Aggregator, ClassifierBank, Lookahead, Sensor
from lar_cli.models.recognizer import ActiveRecognizer, ModelSpec, Trajectory, answer

__all__ = [
    "Actor",
    "ActiveRecognizer",
    "Aggregator",
    "ClassifierBank",
    "Lookahead",
    "ModelSpec",
    "Sensor",
    "Trajectory",
    "answer",
]
