"""Test helpers shared by the suite: hand-made guides (``guides``), statistics with stated criteria
(``stats``, ``chi2``), records (``records``), configs (``configs``), the command line (``cli``), BSDF
roughness (``roughness``). Imported as ``helpers.<module>`` (``tests/`` is on the path)."""
import os

#: the checkout
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
