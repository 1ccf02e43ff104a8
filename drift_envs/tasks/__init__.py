"""MVS tasks: each supplies scene content, reset sampling, success, state and an expert."""
