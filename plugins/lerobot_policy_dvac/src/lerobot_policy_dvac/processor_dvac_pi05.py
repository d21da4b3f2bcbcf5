"""The processors of ``dvac_pi05`` are the upstream ``pi05`` ones (DVAC changes inference, not the data)."""

from lerobot.policies.pi05.processor_pi05 import (
    make_pi05_pre_post_processors as make_dvac_pi05_pre_post_processors,
)

__all__ = ["make_dvac_pi05_pre_post_processors"]
