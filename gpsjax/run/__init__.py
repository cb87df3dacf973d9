"""The run shell: task (the protocol a task fills in), run_config (settings and their
merge), run_files (the run directory, its lock and metrics), checkpoint, trace_cache,
report (plots and the summary) and experiment (build, iterate, resume, load). Layered:
experiment over report over run_files over run_config.
"""
