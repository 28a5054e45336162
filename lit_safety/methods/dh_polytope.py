"""DH with a polytope of controls: K hyperplanes, the action safe iff it satisfies every one.

One hyperplane a(x)·u + b(x) >= 0 rules out controls on one side only. Where the risk is the
steering's size whichever way, as on the embedded highway data (docs: "Why the members rank
risky steps so poorly"), two rows can say |steering| <= c and one cannot. Measured on the
demo's collection (ae-conv, 15 epochs, seed 42, every frame), test AUC of the action value:
0.709 with one row, 0.794 with two, 0.780 with four. The rows feed the QP as they are; the
loss is DH's hinge on min_k a_k·u + b_k.
"""

from __future__ import annotations

from lit_safety.methods.dh import DH
from lit_safety.registry import METHODS


@METHODS.register("dh-polytope")
class PolytopeDH(DH):
    def __init__(self, *args, rows: int = 2, **kwargs):
        super().__init__(*args, rows=rows, **kwargs)
