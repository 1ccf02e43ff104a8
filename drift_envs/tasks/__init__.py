"""MVS tasks: each supplies scene content, reset sampling, success and state (and a task
environment class, the task with :class:`drift_envs.mvs_env.MVSEnv`)."""
