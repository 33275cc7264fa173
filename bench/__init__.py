"""The experiment side: tasks, and later the runner, sweeps and tables."""
from data_collection._quiet import import_gymnasium_robotics

import_gymnasium_robotics()
