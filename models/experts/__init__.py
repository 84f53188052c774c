"""Expert trajectories for training the motion field (ARCHITECTURE.md §2).

For each context (start, goal):
1. a rest-to-rest interpolating quintic spline runs from start to goal through `n_via`
   interior via-points at the phases s_i = i / (n_via + 1); for fixed n_via the curve is
   linear in the via-points (`splines.via_point_operators`), so a whole CMA-ES population is
   one matrix product;
2. CMA-ES optimises the via-points against a dense (128-point) phase integral of a
   collision hinge on the analytic signed distance, a position-limit hinge, path length and
   smoothness (|Q''|^2). Several restarts from a straight line and random lateral bends find
   different homotopy classes; OMPL RRT-Connect seeds the contexts that no restart solves
   (its simplified path, resampled at the via-point phases, is the initial mean);
3. every distinct optimum that Coal finds collision free (and inside the position bounds) gets
   `per_context` noisy copies (independent Gaussian noise on every via-point, sigma well
   below the optimum's clearance); copies that fail the exact Coal check are dropped;
4. kept splines are evaluated at H phases with their first and second phase derivatives.

Each context draws from its own seed, derived from (seed, context index), so a dataset does
not depend on the number of workers. OMPL's global RNG can only be seeded once per process,
so each seeded RRT call runs in a freshly forked process (`baselines.ompl_forked.plan_rrt_isolated`)
from a process that never draws OMPL random numbers itself; generate_dataset warns when the
calling process already has (then RRT-seeded contexts are not reproducible).

Nothing crosses a process boundary as a pickle: the RRT child sends its path as `np.save`
bytes, a generation worker its ContextResult as `np.savez` bytes (`ContextResult.to_bytes`).

The Panda (robot "panda") runs the same steps in joint space (d = 7): each context is one seeded
`sample_panda_scene` instance whose picking query is (start, goal); the cost measures the arm's
covering spheres against the obstacles and the floor; RRT-Connect plans in joint space with Coal
as its state validity (`models.worlds.state_checker`); Coal checks every kept trajectory at
sub-steps of 1 cm (`experts/panda.py`).

One job per module:
    dataset.py     ExpertSet (the dataset record, .npz save/load, resampling), summary
    config.py      ExpertConfig, per-robot and per-scene defaults
    cost.py        the capped signed-distance field and the via-point cost of a population
    panda.py       the Panda's contexts, covering-sphere clearance field and exact check
    solver.py      one context: draw it, CMA-ES restarts, RRT seeds (baselines.ompl_forked), noisy copies
    generation.py  generate_dataset: the forked worker pool, thread limits, metadata
    ray_pool.py    the contexts as Ray tasks (optional), bytes in and out
"""
from .config import SCENE_DEFAULTS, ExpertConfig, default_config
from .dataset import ExpertSet, summary
from .generation import code_version, generate_dataset
from .solver import ContextResult, solve_context

__all__ = ["ExpertSet", "ExpertConfig", "ContextResult", "generate_dataset", "solve_context",
           "default_config", "summary", "SCENE_DEFAULTS", "code_version"]
