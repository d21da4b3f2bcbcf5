"""The processors of ``dvac_smolvla`` are the upstream ``smolvla`` ones (DVAC changes inference, not the data)."""

from lerobot.policies.smolvla.processor_smolvla import (
    make_smolvla_pre_post_processors as make_dvac_smolvla_pre_post_processors,
)

__all__ = ["make_dvac_smolvla_pre_post_processors"]
