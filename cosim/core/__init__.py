"""The co-simulation core: system configurations, schedules, the master and its run records,
real-time pacing, logs, process isolation and the errors of the whole ``cosim`` package.

Imports plant_models (constants) and fmpy; nothing of the other ``cosim`` sub-packages."""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "CosimError": "errors", "ConfigError": "errors", "BuildError": "errors", "BundleConflictError": "errors",
    "FmiCallError": "errors", "RunFailed": "errors", "HostError": "errors",
    "SystemConfig": "system_records", "load_system": "system", "system_from_dict": "system",
    "Schedule": "schedule", "ScheduleTable": "schedule",
    "run_system": "master", "RunResult": "records", "SupervisedStop": "supervision", "StallInjection": "supervision",
    "run_in_subprocess": "isolation", "RealtimeSection": "realtime",
})
