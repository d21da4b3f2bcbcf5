"""MetaWorld benchmark: environments and test conditions (``envs``), phase labels from simulator
state (``phases``) and scripted-expert demonstrations stored as Parquet (``data``).

Importing this package is cheap; MetaWorld, MuJoCo and pyarrow are imported by the submodules.
"""
