"""lcv: the framework core of lcv-swarm.

The paper's control law ``v = sum_j (P @ S)_j V_j`` (Jacobs et al., 2022), its measurement library
and the task definitions, as pure numpy. Nothing here opens a socket, a file handle it did not get
passed, or reads a clock: the agent and world processes and the batch engine all build on it.
"""

__version__ = "0.1.0"
