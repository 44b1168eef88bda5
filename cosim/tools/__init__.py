"""Tools around the co-simulation: the benchmark, sweeps and weight tuning on Dask, the SSP
export, the HIL soak and its report, and our C importer with its checks (``c_host``,
``host_check``). Imports ``cosim.core``, ``cosim.packaging`` and ``cosim.paper``."""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "run_bench": "bench", "run_sweep": "sweep", "load_sweep": "sweep", "export_ssp": "ssp_export",
    "run_soak": "hil_soak", "check_c_host": "host_check",
})
