# ruff: noqa: I001  (import order = registration order = the order `bench methods` lists)
"""Key-state labellers. Each module registers itself with `bench.labelling.register`;
importing this package fills the registry (one import line per labeller module)."""

from methods import ground_truth, last_state  # noqa: F401
from methods import infocon  # noqa: F401
from methods import awe  # noqa: F401
from methods import llm_clip  # noqa: F401
from methods import uniform, random_states  # noqa: F401
from methods import keyframe  # noqa: F401
from methods import seqnmf  # noqa: F401
