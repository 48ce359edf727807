"""SDT: Specification-conditioned Decision Transformer for offline safe RL.

Subpackages are imported explicitly (``sdt.tasks``, ``sdt.envs``, ``sdt.behavior``);
importing ``sdt`` itself loads nothing heavy.
"""
