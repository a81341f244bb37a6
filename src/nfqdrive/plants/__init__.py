"""Plants: simulated and real drives behind one protocol, ``step(u) -> Reading``."""

from nfqdrive.plants.protocol import Plant, Reading, check_amplifier_input

__all__ = ["Plant", "Reading", "check_amplifier_input"]
