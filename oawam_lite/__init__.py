"""oawam_lite: a notebook-first tutorial and reproduction kit of OA-WAM.

The same library runs the reduced `lite` configuration on a laptop CPU and the
paper's full `paper` configuration on GPUs; see `oawam_lite.config`.
"""

from .config import Config, get_config, preset_from_env, variant

__all__ = ["Config", "get_config", "preset_from_env", "variant"]
__version__ = "0.1.0"
