"""``DVACDiffusionPolicy``: LeRobot's ``DiffusionPolicy`` executing DVAC's N_exec (same parameters, same state dict)."""

from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from dvac.integrations.lerobot_policy import DVACPolicyMixin

from .configuration_dvac_diffusion import DVACDiffusionConfig


class DVACDiffusionPolicy(DVACPolicyMixin, DiffusionPolicy):
    """``DiffusionPolicy`` with DVAC's ``select_action`` / ``predict_action_chunk`` / ``reset`` (see DVACPolicyMixin)."""

    config_class = DVACDiffusionConfig
    name = "dvac_diffusion"
