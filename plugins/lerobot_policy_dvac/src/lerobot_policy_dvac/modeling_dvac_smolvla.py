"""``DVACSmolVLAPolicy``: LeRobot's ``SmolVLAPolicy`` executing DVAC's N_exec (same parameters, same state dict)."""

from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from dvac.integrations.lerobot_policy import DVACPolicyMixin

from .configuration_dvac_smolvla import DVACSmolVLAConfig


class DVACSmolVLAPolicy(DVACPolicyMixin, SmolVLAPolicy):
    """``SmolVLAPolicy`` with DVAC's ``select_action`` / ``predict_action_chunk`` / ``reset`` (see DVACPolicyMixin)."""

    config_class = DVACSmolVLAConfig
    name = "dvac_smolvla"
