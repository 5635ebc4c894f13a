"""Urban sidewalk simulator emulating MetaUrban's PointNav / SocialNav.

world (procedural city, routes, tasks), render (JAX ray-cast cameras), pedestrians (ORCA),
env (pure functional reset / step), expert (privileged planner), metrics (SR, SPL, Cost, SNS,
RC). Import the submodules directly; this package imports nothing heavy.
"""
