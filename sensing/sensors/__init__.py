"""Learned sensors: raw soft-sensor signals to segment configuration (or any target).

``sensorarm`` simulates a sensorised arm; ``clock`` finds the sensor clock's offset from the
mocap's; ``dataset`` aligns sensors with mocap targets into training blocks; ``regressors``
holds the ridge, MLP and temporal models; ``metrics`` scores them; ``export`` saves, loads and runs trained models.
``calibration`` maps each session's raw channels into one training channel space (sensors
remounted between sessions), ``session_maps`` calibrates a new session from its recordings, ``shift`` names the channels of a session that disagree with
the others, ``synthetic_sessions`` simulates sessions with freshly mounted sensors.  Names load on
first use (torch is imported only when needed).
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "Block": "sensing.sensors.dataset",
    "ClockOffset": "sensing.sensors.clock",
    "CLOCK_AGREEMENT_SAMPLES": "sensing.sensors.clock",
    "SensorDataset": "sensing.sensors.dataset",
    "build_dataset": "sensing.sensors.dataset",
    "estimate_clock_offset": "sensing.sensors.clock",
    "output_clock_offset": "sensing.sensors.clock",
    "output_fields": "sensing.sensors.dataset",
    "sensor_matrix": "sensing.sensors.dataset",
    "check_sensor_columns": "sensing.sensors.dataset",
    "input_statistics": "sensing.sensors.dataset",
    "find_frames": "sensing.sensors.dataset",
    "find_sensors": "sensing.sensors.dataset",
    "sensor_inputs": "sensing.sensors.dataset",
    "CONFIGURATION": "sensing.sensors.dataset",
    "DEFAULT_SENSOR_CHANNEL": "sensing.sensors.dataset",
    "CARD_FORMAT": "sensing.sensors.export",
    "CARD_VERSION": "sensing.sensors.export",
    "LoadedModel": "sensing.sensors.export",
    "model_card": "sensing.sensors.export",
    "write_model_files": "sensing.sensors.export",
    "save_model": "sensing.sensors.export",
    "load_model": "sensing.sensors.export",
    "load_torchscript": "sensing.sensors.export",
    "onnx_session": "sensing.sensors.export",
    "export_parity": "sensing.sensors.export",
    "sliding_windows": "sensing.sensors.export",
    "estimate_recording": "sensing.sensors.export",
    "ESTIMATE_CHANNEL": "sensing.sensors.export",
    "InputCheck": "sensing.sensors.export",
    "SensorInputWarning": "sensing.sensors.export",
    "check_inputs": "sensing.sensors.export",
    "SPAN_FACTOR": "sensing.sensors.export",
    "TrainResult": "sensing.sensors.export",
    "train_sensor_model": "sensing.sensors.export",
    "save_trained": "sensing.sensors.export",
    "auto_groups": "sensing.sensors.export",
    "rmse": "sensing.sensors.metrics",
    "r2_score": "sensing.sensors.metrics",
    "prediction_lag": "sensing.sensors.metrics",
    "moving_mask": "sensing.sensors.metrics",
    "RegressionMetrics": "sensing.sensors.metrics",
    "evaluate": "sensing.sensors.metrics",
    "plot_prediction": "sensing.sensors.metrics",
    "plot_scatter": "sensing.sensors.metrics",
    "plot_training": "sensing.sensors.metrics",
    "RidgeRegressor": "sensing.sensors.regressors",
    "LaggedRidgeRegressor": "sensing.sensors.regressors",
    "MLPRegressor": "sensing.sensors.regressors",
    "TemporalRegressor": "sensing.sensors.regressors",
    "make_regressor": "sensing.sensors.regressors",
    "REGRESSORS": "sensing.sensors.regressors",
    "SensorArmParams": "sensing.sensors.sensorarm",
    "SENSOR_ANGLES_DEG": "sensing.sensors.sensorarm",
    "fibre_strains": "sensing.sensors.sensorarm",
    "second_order_response": "sensing.sensors.sensorarm",
    "sensor_voltages": "sensing.sensors.sensorarm",
    "SENSOR_KEYS": "sensing.sensors.sensorarm",
    "simulate_sensor_arm": "sensing.sensors.sensorarm",
    "ChannelReference": "sensing.sensors.calibration",
    "ChannelMap": "sensing.sensors.calibration",
    "SessionCalibration": "sensing.sensors.calibration",
    "fit_reference": "sensing.sensors.calibration",
    "fit_channel_map": "sensing.sensors.calibration",
    "rest_channel_map": "sensing.sensors.calibration",
    "default_map": "sensing.sensors.calibration",
    "calibrate_dataset": "sensing.sensors.calibration",
    "calibration_from_recording": "sensing.sensors.session_maps",
    "rest_calibration": "sensing.sensors.session_maps",
    "stretch_clock_offset": "sensing.sensors.session_maps",
    "split_calibration": "sensing.sensors.calibration",
    "session_calibration_of": "sensing.sensors.calibration",
    "calibrate_inputs": "sensing.sensors.calibration",
    "segment_groups": "sensing.sensors.calibration",
    "CALIBRATION_S": "sensing.sensors.calibration",
    "AUGMENT_DEFAULTS": "sensing.sensors.calibration",
    "CALIBRATION_FORMAT": "sensing.sensors.calibration",
    "ChannelConsistency": "sensing.sensors.shift",
    "ShiftCheck": "sensing.sensors.shift",
    "consistency_reference": "sensing.sensors.shift",
    "check_shift": "sensing.sensors.shift",
    "GAIN_MARGIN": "sensing.sensors.shift",
    "OFFSET_MARGIN": "sensing.sensors.shift",
    "SEEN_FACTOR": "sensing.sensors.shift",
    "consistency_fit": "sensing.sensors.shift",
    "monomials": "sensing.sensors.shift",
    "SessionParams": "sensing.sensors.synthetic_sessions",
    "SessionSet": "sensing.sensors.synthetic_sessions",
    "simulate_session": "sensing.sensors.synthetic_sessions",
    "session_set": "sensing.sensors.synthetic_sessions",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
