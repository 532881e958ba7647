"""What every config section shares: the error that names the bad key, and the strict base model."""

from __future__ import annotations

import logging
import warnings
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, model_validator

log = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A config that cannot be used; the message names the offending key."""


class Section(BaseModel):
    """The base of every config section (the generalization, tune and pretrain configs' too): unknown keys
    are refused by name, assignments validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # Keys a section renamed (old name -> new name): a config with the old name still loads, with a
    # deprecation message naming both, so that users' configs and older runs' stored configs keep working.
    renamed: ClassVar[dict[str, str]] = {}

    @model_validator(mode="before")
    @classmethod
    def _renamed_keys(cls, data: Any) -> Any:
        if not cls.renamed or not isinstance(data, dict) or not set(cls.renamed) & set(data):
            return data
        data = dict(data)
        for old, new in cls.renamed.items():
            if old not in data:
                continue
            if new in data:
                raise ValueError(f"{old!r} is the old name of {new!r}; give only {new!r}")
            message = f"config key {old!r} is deprecated: it is now {new!r} (same meaning); the old name still works"
            warnings.warn(message, DeprecationWarning, stacklevel=2)
            log.warning(message)
            data[new] = data.pop(old)
        return data
