"""CHORUS: one VLA policy for every robot of a heterogeneous team, run decentralized.

Each robot runs its own copy of the shared policy on its own cameras, state and identity prompt;
nothing is exchanged between robots at inference.
"""

__version__ = "0.1.0"
