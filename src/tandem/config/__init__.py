"""Run configurations: the TOML model, loading with ``--set`` overrides, and building a run."""

from tandem.config.loading import ConfigError, load_config
from tandem.config.model import RunConfig

__all__ = ["ConfigError", "RunConfig", "load_config"]
