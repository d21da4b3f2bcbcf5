"""The processors of ``dvac_diffusion`` are the upstream ``diffusion`` ones (DVAC changes inference, not the data)."""

from lerobot.policies.diffusion.processor_diffusion import (
    make_diffusion_pre_post_processors as make_dvac_diffusion_pre_post_processors,
)

__all__ = ["make_dvac_diffusion_pre_post_processors"]
