"""``--policy.type=dvac_pi0``: LeRobot's ``PI0Config`` plus the DVAC fields (``--policy.dvac_alpha=2`` ...)."""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config

from dvac.integrations.lerobot_policy import DVACConfigFields


@PreTrainedConfig.register_subclass("dvac_pi0")
@dataclass
class DVACPI0Config(PI0Config, DVACConfigFields):
    """``PI0Config`` (every upstream field, same defaults) and :class:`DVACConfigFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.dvac_rule()  # a bad dvac_* value is refused when the config is parsed, naming the field
