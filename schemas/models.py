"""The sensor models and fusion modes a map can be made with: every name, and what each model needs, in
one place. The command line offers these names (services/commands/flags.py), the mapper runs them
(services/mapper/service.py picks each model's update from ``needs_covariance`` and ``conventional``), and
the maps record them. docs/sensor_model.md derives the models.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

SensorModelName = Literal["halting", "simplified", "uncertainty", "case4"]
ConventionalModel = Literal["halting", "simplified"]  # the updates that take exact sensor poses
UncertainModel = Literal["uncertainty", "case4"]  # the updates that take each reading's pose covariance
FusionMode = Literal["independent", "gated", "ci"]
OrderingName = Literal["hard", "soft", "soft_pblk"]


@dataclass(frozen=True)
class SensorModel:
    name: SensorModelName
    # Each reading takes its sensor-pose covariance (services/mapper/update_uncertain.py) instead of the
    # conventional update (services/mapper/update.py).
    needs_covariance: bool
    # The conventional update the model falls back to where readings carry no covariance: a conventional
    # map's per-scan IR fusion and the dynamic layer (services/mapper/sensor_fusion.py, dynamic.py).
    conventional: ConventionalModel
    summary: str  # one line for --help


SENSOR_MODELS: dict[SensorModelName, SensorModel] = {
    m.name: m
    for m in (
        SensorModel("halting", False, "halting", "the conventional Bayesian update, exact O(N) per beam"),
        SensorModel("simplified", False, "simplified", "log-odds baseline"),
        SensorModel(
            "uncertainty", True, "halting",
            "Min et al. 1997: the halting model spread over each reading's pose error; equal to halting at zero "
            "covariance",
        ),
        SensorModel("case4", True, "halting", "the paper's widened baseline"),
    )
}
SENSOR_MODEL_NAMES: tuple[SensorModelName, ...] = get_args(SensorModelName)
UNCERTAIN_MODELS: tuple[UncertainModel, ...] = get_args(UncertainModel)
FUSION_MODES: tuple[FusionMode, ...] = get_args(FusionMode)
ORDERINGS: tuple[OrderingName, ...] = get_args(OrderingName)

assert tuple(SENSOR_MODELS) == SENSOR_MODEL_NAMES
assert tuple(n for n, m in SENSOR_MODELS.items() if m.needs_covariance) == UNCERTAIN_MODELS
