"""The paper's side: its Table II scenarios and table, the tracking and torque reports, the
excitation protocol, data collection and the demo. Imports ``cosim.core`` and ``cosim.packaging``."""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "paper_table2": "scenarios", "paper_test": "scenarios", "system_toml": "scenarios", "system_path": "scenarios",
    "start_posture_rad": "scenarios", "run_table2": "table2", "write_tracking_report": "tracking_report",
    "report_for_run": "tracking_report", "summarize": "tracking_report", "collect": "collect",
    "build_excitation": "excitation", "run_demo": "demo", "train_and_report": "torque_report",
})
