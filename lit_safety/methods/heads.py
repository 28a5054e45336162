"""The heads a member may have, by name: the hidden sizes of its constraint MLP.

``member`` is the paper's member; ``deeper`` and ``wider`` are its large single-model baselines
(Table 1), of about the parameters of a five-member pool. A module of its own, so that a sweep
file's heads are checked without importing the methods (and Lightning).
"""

HEADS = {"member": (64, 64), "deeper": (95,) * 5, "wider": (220, 220)}
