"""What every config section shares: the error that names the bad key, and the strict base model."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class ConfigError(ValueError):
    """A config that cannot be used; the message names the offending key."""


class Section(BaseModel):
    """The base of every config section (the generalization, tune and pretrain configs' too): unknown keys
    are refused by name, assignments validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
