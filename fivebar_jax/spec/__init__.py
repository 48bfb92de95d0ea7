"""The specs of what fivebar writes for the robot, each in ONE table of plain Python data.

Bottom layer: standard library only, imports nothing of fivebar_jax. Every other copy of
these facts is generated from here (``python -m fivebar_jax.export.codegen``: the C header
and tables of export/runtime, the loader's test corpus, the fuzz dictionary) or reads them
at run time (``fivebar_jax.model.params.validate_params``, ``fivebar_jax.export.gainfile``).

  errors    ``STATUS``: the loader's/validator's codes (name, number, summary, meaning);
            ``FAULTS``: the runtime's latched faults (name, number, stop, meaning)
  ranges    ``PHYSICAL_RANGES``: the physical range of every model and actuator value;
            ``RATING``: the hardware's rating
  limits    ``RUNTIME_LIMITS``: the runtime monitors' settings, range and safe default
  layout    ``GAIN_FILE``, ``PLANT_FILE``, ``ROBOT_FILE``: sections and keys (type, length,
            range, unit, doc); ``GAIN_RULES``: the validator's rules in the order they run
"""

from fivebar_jax.spec.errors import FAULTS, STATUS, Fault, Status, fault_number, status_number
from fivebar_jax.spec.layout import (GAIN_FILE, GAIN_RULES, PLANT_FILE, ROBOT_FILE, FileLayout,
                                     Key, Rule, Section, model_identity_values)
from fivebar_jax.spec.limits import RUNTIME_LIMITS, RuntimeLimit, default_limits
from fivebar_jax.spec.ranges import PHYSICAL_RANGES, RATING, Range

__all__ = ["STATUS", "FAULTS", "Status", "Fault", "status_number", "fault_number",
           "PHYSICAL_RANGES", "RATING", "Range", "RUNTIME_LIMITS", "RuntimeLimit",
           "default_limits", "GAIN_FILE", "PLANT_FILE", "ROBOT_FILE", "GAIN_RULES",
           "FileLayout", "Section", "Key", "Rule", "model_identity_values"]
