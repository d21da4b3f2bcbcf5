"""``DVACPI05Policy``: LeRobot's ``PI05Policy`` executing DVAC's N_exec (same parameters, same state dict)."""

from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from dvac.integrations.lerobot_policy import DVACPolicyMixin

from .configuration_dvac_pi05 import DVACPI05Config


class DVACPI05Policy(DVACPolicyMixin, PI05Policy):
    """``PI05Policy`` with DVAC's ``select_action`` / ``predict_action_chunk`` / ``reset`` (see DVACPolicyMixin)."""

    config_class = DVACPI05Config
    name = "dvac_pi05"
