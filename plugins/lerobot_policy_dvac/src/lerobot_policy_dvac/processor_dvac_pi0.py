"""The processors of ``dvac_pi0`` are the upstream ``pi0`` ones (DVAC changes inference, not the data)."""

from lerobot.policies.pi0.processor_pi0 import (
    make_pi0_pre_post_processors as make_dvac_pi0_pre_post_processors,
)

__all__ = ["make_dvac_pi0_pre_post_processors"]
