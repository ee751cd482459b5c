"""The role registry (pew_runtime.contract.roles) is the one list every layer reads its roles
from."""

from __future__ import annotations

import pytest

from pew_runtime.contract import models, roles
from pew_runtime.contract.spec import DEFAULT_SPEC


def test_every_role_has_an_io_contract_and_one_description_per_form() -> None:
    assert list(roles.ROLES) == list(models.MODEL_ROLES)
    for name, role in roles.ROLES.items():
        assert role.name == name and role.onnx
        inputs, outputs = models.role_io(name, DEFAULT_SPEC)
        assert inputs and outputs
    with pytest.raises(models.ModelError, match="unknown model role 'nope'; known: pew, "):
        models.role_io("nope", DEFAULT_SPEC)


def test_derived_lists_come_from_the_registry() -> None:
    assert set(roles.TRAINED_ROLES) == set(roles.ROLES) - {"rgb-features"}
    assert roles.INT8_ROLES == ("pew", "rgb-features")
    for model_set in (roles.PEW_HRL_ROLES, roles.LIDAR_ROLES, roles.DWA_ROLES):
        assert set(model_set) <= set(roles.TRAINED_ROLES)
    assert models.DEFAULT_ROLES == roles.PEW_HRL_ROLES == ("pew", "hl", "ll")


def test_training_and_export_read_the_same_registry() -> None:
    pytest.importorskip("torch")
    from export.cli import INT8_ROLES
    from training.nets.checkpoint import ROLES

    assert ROLES == roles.TRAINED_ROLES and INT8_ROLES == roles.INT8_ROLES
