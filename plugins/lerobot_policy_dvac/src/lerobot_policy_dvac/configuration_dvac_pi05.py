"""``--policy.type=dvac_pi05``: LeRobot's ``PI05Config`` plus the DVAC fields (``--policy.dvac_alpha=2`` ...)."""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from dvac.integrations.lerobot_policy import DVACConfigFields


@PreTrainedConfig.register_subclass("dvac_pi05")
@dataclass
class DVACPI05Config(PI05Config, DVACConfigFields):
    """``PI05Config`` (every upstream field, same defaults) and :class:`DVACConfigFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.dvac_rule()  # a bad dvac_* value is refused when the config is parsed, naming the field
