"""nfqdrive: learn DC-motor speed controllers with Neural Fitted Q Iteration (Hafner & Riedmiller).

Parts (each knows as little as it can about the others):

- ``nfqdrive.plants``: simulated and real drives behind one protocol, ``step(u) -> Reading``.
- ``nfqdrive.nfq``: generic Neural Fitted Q Iteration over arrays.
- ``nfqdrive.control``: speed controllers (integrating-output NFQ, PID) behind one call protocol.
- ``nfqdrive.data``: transition logs on disk.
- ``nfqdrive.evaluation``: tasks, metrics, the optimality bound, figures.
- ``nfqdrive.experiments``: the paper's experiments as functions.
- ``nfqdrive.runtime``: the fixed-rate loop for real motors.
"""

__version__ = "0.1.0"
