"""The experiment side: tasks, data, evaluation, sweeps and reports (README.md, "Layout")."""
from data_collection._quiet import import_gymnasium_robotics

import_gymnasium_robotics()
