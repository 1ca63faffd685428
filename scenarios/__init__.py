"""Scenario files shipped with refpts-env (import name ``refpts_scenarios``): TOML scenarios and SUMO networks.

Data only: ``refpts_env.scenario.load_scenario(name)`` finds ``<name>.toml`` here and the SUMO
backend its ``networks/<name>/`` files, through ``importlib.resources`` (so they resolve inside
an installed package, not the working directory). ``build_networks.py`` regenerates the networks.
"""
