"""``--policy.type=dvac_diffusion``: LeRobot's ``DiffusionConfig`` plus the DVAC fields (``--policy.dvac_alpha=2`` ...)."""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

from dvac.integrations.lerobot_policy import DVACConfigFields


@PreTrainedConfig.register_subclass("dvac_diffusion")
@dataclass
class DVACDiffusionConfig(DiffusionConfig, DVACConfigFields):
    """``DiffusionConfig`` (every upstream field, same defaults) and :class:`DVACConfigFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.dvac_rule()  # a bad dvac_* value is refused when the config is parsed, naming the field
