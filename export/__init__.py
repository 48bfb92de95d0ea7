"""Export to the robot: the gain file (``gainfile``), its C-header and ros2_control forms, and
the C99 runtime under ``runtime/`` (controller library, strict loader, the ``fivebar-rt`` 1 kHz
loop), built and driven from Python by ``runtime``.

    from fivebar_jax.export import make_gain_file, write_gain_file, build_runtime, run_simulated
"""

from fivebar_jax.export.gainfile import (  # noqa: F401
    ERROR_CODES,
    PLANT_SCHEMA,
    ROBOT_SCHEMA,
    RATED_TORQUE_NM,
    RATED_VELOCITY_RAD_S,
    SCHEMA,
    GainFile,
    GainFileError,
    Limits,
    make_gain_file,
    check_robot,
    make_provenance,
    parse_gain_file,
    read_gain_file,
    read_plant_file,
    read_robot_file,
    render_c_header,
    render_gain_file,
    render_ros2_yaml,
    write_c_header,
    write_gain_file,
    write_plant_file,
    write_robot_file,
    write_ros2_yaml,
)
from fivebar_jax.export.runner import (  # noqa: F401,E402
    RuntimeBuildError,
    build_runtime,
    eval_torques,
    model_terms,
    run_simulated,
    runtime_source_dir,
    step_controller,
    write_reference_csv,
)
