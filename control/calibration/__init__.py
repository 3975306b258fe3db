"""Joint-free self-calibration of parallel robots (paper 000 §4, §5.2): identify the joint centres from
camera-measured poses at known leg conditions (joint limits), without reading any joint value.

- :mod:`.data`: ``LimitRecording`` (poses + which leg sat at which limit), ``DifferentialRecording``,
  ``CalibrationResult``.
- :mod:`.methods`: ``calibrate_pairs`` (eqs 21/30), ``calibrate_rough_limits`` (eq 20),
  ``calibrate_joint_values`` (eq 29, comparison only), ``calibrate_differential`` (eq 19); least
  squares per leg, standard deviations from the Jacobian, identifiability check (CalibrationError).
- :mod:`.procedure`: the simulated 2^n stretched/tucked procedure (true geometry, pose noise, frames).
- :mod:`.drive_procedure`: the same procedure through an ActuatorBank (CANopen on the HIL world),
  stall detection from the camera pose; the Par4's grid procedure too.
- :mod:`.par4`: the Par4 (paper 001 §7.3): sphere-centre parameterization (A = E_lo − c, B = E_hi − c,
  L per arm), pairs / joint-values / rough-limits, the completed model for the file, the grid procedure
  (only 6 of the 16 all-at-a-stop configurations are reachable) and the seeded perturbed truth.
- :mod:`.robot_file`: write a calibrated robot TOML that ``load_robot`` reads.
- :mod:`.run`: one run end to end (what ``jointfree calibrate`` calls).
"""
