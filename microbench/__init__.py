"""microbench: reinforcement learning (STM-Q) on a micropositioning push bench.

Importing the package registers the Gymnasium environment `microbench/Push-v0` and gives the
learners their plugin loader (`learners.plugins.set_loader`: the entry-point group
`microbench.learners`, read as the backends' is, by `drivers.plugins.EntryPointGroup`).
"""

__version__ = "0.1.0"


def _register_gym_env() -> None:
    try:
        import gymnasium
    except ImportError:  # gymnasium is a dependency; this guards only broken installs
        return
    if "microbench/Push-v0" not in gymnasium.registry:
        gymnasium.register(id="microbench/Push-v0", entry_point="microbench.gym_env:PushEnv")


def _give_learners_their_plugins() -> None:
    from drivers.plugins import EntryPointGroup
    from learners import plugins
    plugins.set_loader(EntryPointGroup(plugins.GROUP, plugins.problem))


_register_gym_env()
_give_learners_their_plugins()
