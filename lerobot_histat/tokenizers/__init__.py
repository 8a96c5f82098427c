"""Action tokenizers: HiST-AT and the six baselines of the paper, behind one interface.

Select one with ``--policy.tokenizer.type=<name>``; ``REGISTRY`` maps each name to its module class.
"""

from lerobot_histat.tokenizers.base import (
    REGISTRY,
    ActionTokenizer,
    TokenizerConfig,
    TokenizerInputError,
    TokenizerOutput,
    make_tokenizer,
    register_tokenizer,
)

# Importing the modules runs their @register_tokenizer decorators.
from lerobot_histat.tokenizers import (  # noqa: E402,F401
    binning,
    fast,
    histat,
    lfq,
    lipvq,
    mlp,
    vq,
)

__all__ = [
    "ActionTokenizer",
    "REGISTRY",
    "TokenizerConfig",
    "TokenizerInputError",
    "TokenizerOutput",
    "make_tokenizer",
    "register_tokenizer",
]
