"""adamatcher-jax: AdaMatcher (Huang et al., CVPR 2023) detector-free matching in JAX / Flax NNX.

Public names:
    AdaMatcherConfig, outdoor, tiny      configuration and presets
    AdaMatcher                           the NNX model (one pair per call, static shapes)
    functional                           pure (variables, images) -> Matches for jit / vmap / grad
    Matches, Intermediates               result pytrees
    Matcher, match_images, MatchResult   high-level matching of paths / arrays
    load_official, export_official       official checkpoint <-> parameters
"""

from .api import functional
from .config import AdaMatcherConfig, outdoor, tiny
from .convert import CheckpointError, export_official, load_official, read_state_dict
from .matcher import Matcher, MatchResult, match_images
from .nn.model import AdaMatcher
from .types import Intermediates, Matches

__all__ = [
    "AdaMatcher",
    "AdaMatcherConfig",
    "CheckpointError",
    "Intermediates",
    "Matcher",
    "MatchResult",
    "Matches",
    "export_official",
    "functional",
    "load_official",
    "match_images",
    "outdoor",
    "read_state_dict",
    "tiny",
]
__version__ = "0.1.0"
