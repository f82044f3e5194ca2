"""The simulator side of the kit (docs/design.md §4-5): LIBERO env wrapper, scripted expert,
demonstration writer and the seven perturbation axes. Import submodules explicitly
(`from oawam_lite.sim.env import LiberoEnv`) so `import oawam_lite` never loads MuJoCo."""
