"""Where demonstrations come from: Minari datasets, DAPG-regenerated expert sets, human demos, block expert."""
from data_collection._quiet import import_gymnasium_robotics

import_gymnasium_robotics()
