"""``--policy.type=dvac_smolvla``: LeRobot's ``SmolVLAConfig`` plus the DVAC fields (``--policy.dvac_alpha=2`` ...)."""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from dvac.integrations.lerobot_policy import DVACConfigFields


@PreTrainedConfig.register_subclass("dvac_smolvla")
@dataclass
class DVACSmolVLAConfig(SmolVLAConfig, DVACConfigFields):
    """``SmolVLAConfig`` (every upstream field, same defaults) and :class:`DVACConfigFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.dvac_rule()  # a bad dvac_* value is refused when the config is parsed, naming the field
