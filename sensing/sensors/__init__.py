"""Learned sensors: raw soft-sensor signals to segment configuration (or any target).

``sensorarm`` simulates a sensorised arm; ``dataset`` aligns sensors with mocap targets
into training blocks; ``regressors`` holds the ridge, MLP and temporal models;
``metrics`` scores them; ``export`` saves, loads and runs trained models.  Names load on
first use (torch is imported only when needed).
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "Block": "sensing.sensors.dataset",
    "ClockOffset": "sensing.sensors.dataset",
    "SensorDataset": "sensing.sensors.dataset",
    "build_dataset": "sensing.sensors.dataset",
    "estimate_clock_offset": "sensing.sensors.dataset",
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
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
