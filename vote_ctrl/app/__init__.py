"""The application layer: what every command that runs a policy shares (the policy choice and
its start, a series of episodes, the run's totals and tables) and the simulation commands
(``sim``, ``eval``, ``collect``). ``sim/`` keeps the simulated world only; ``hw`` and
``bench`` build on this layer, never on a command of another."""
