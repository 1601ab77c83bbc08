"""The runtime: composes the arm stack, the planner (thread or worker process) and the control
loop into one episode life cycle, used unchanged by sim, eval, collect, bench and hw."""
