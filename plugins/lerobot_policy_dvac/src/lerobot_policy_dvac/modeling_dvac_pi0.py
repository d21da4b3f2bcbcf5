"""``DVACPI0Policy``: LeRobot's ``PI0Policy`` executing DVAC's N_exec (same parameters, same state dict)."""

from lerobot.policies.pi0.modeling_pi0 import PI0Policy

from dvac.integrations.lerobot_policy import DVACPolicyMixin

from .configuration_dvac_pi0 import DVACPI0Config


class DVACPI0Policy(DVACPolicyMixin, PI0Policy):
    """``PI0Policy`` with DVAC's ``select_action`` / ``predict_action_chunk`` / ``reset`` (see DVACPolicyMixin)."""

    config_class = DVACPI0Config
    name = "dvac_pi0"
