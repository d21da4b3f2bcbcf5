"""DVAC variants of LeRobot's flow policies (and DiffusionPolicy) as ``--policy.type`` choices.

Importing the package registers ``dvac_pi0``, ``dvac_pi05``, ``dvac_smolvla`` and ``dvac_diffusion`` with
``PreTrainedConfig``; LeRobot imports it by itself once the distribution is installed
(``register_third_party_plugins``) or with ``--policy.discover_packages_path=lerobot_policy_dvac``.
Each config is the upstream config plus the ``dvac_*`` fields (:class:`dvac.integrations.lerobot_policy.
DVACConfigFields`); each policy is the upstream policy with DVAC's inference
(:class:`dvac.integrations.lerobot_policy.DVACPolicyMixin`) and the upstream state dict, so an upstream
checkpoint loads into it unchanged (strictly). LeRobot finds ``<X>Policy`` in ``modeling_*`` and
``make_<type>_pre_post_processors`` in ``processor_*`` by naming convention; the modeling modules are
imported only when a policy is built.
"""

from .configuration_dvac_diffusion import DVACDiffusionConfig
from .configuration_dvac_pi0 import DVACPI0Config
from .configuration_dvac_pi05 import DVACPI05Config
from .configuration_dvac_smolvla import DVACSmolVLAConfig

__all__ = ["DVACPI0Config", "DVACPI05Config", "DVACSmolVLAConfig", "DVACDiffusionConfig", "UPSTREAM"]

UPSTREAM = {"dvac_pi0": "pi0", "dvac_pi05": "pi05", "dvac_smolvla": "smolvla", "dvac_diffusion": "diffusion"}
"""Each DVAC policy type and the upstream type whose checkpoints (config fields, weights, processors) it takes."""
