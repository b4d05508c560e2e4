"""Plant models: the single source of each plant's equations (env truth, shield nominal model)."""

from esor_gym.plants._common import PlantModel
from esor_gym.plants.acc import ACCModel, ACCParams
from esor_gym.plants.segway import SegwayModel, SegwayParams

__all__ = ["ACCModel", "ACCParams", "PlantModel", "SegwayModel", "SegwayParams"]
