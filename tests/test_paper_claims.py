"""The paper's claims under the documented defaults, on seed 0.

Nothing here is tuned: the defaults are the paper's and docs/model.md's. If a claim stopped holding,
the test fails and the change that broke it needs explaining, not the test."""

import jax
import jax.numpy as jnp
import pytest

import jaxftc
from jaxftc.compensators import KINDS

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow


@pytest.mark.slow
def test_default_scenario_reproduces_the_papers_claims():
    loop = jaxftc.build(jaxftc.Scenario())
    selectors = jnp.stack([loop.with_compensator(k).params.compensator for k in KINDS])
    m = jax.jit(
        jax.vmap(lambda s: jaxftc.rollout_metrics(loop.replace(compensator=s), jax.random.key(0)))
    )(selectors)
    i = {k: j for j, k in enumerate(KINDS)}
    tracking = {k: float(m.tracking_rmse[i[k]]) for k in KINDS}
    # Figs. 5-6: over the compensated half, none > model > nlga
    assert tracking["none"] > tracking["model"] > tracking["nlga"], tracking
    # Fig. 4: on the NLGA-compensated run, the NLGA estimate beats the model-based one
    n = i["nlga"]
    assert float(m.friction_estimate_rmse[n]) < float(m.model_friction_estimate_rmse[n])
    # the pole stays up
    assert float(jnp.max(m.max_abs_excursion_run)) < 0.2
    # docs/model.md sanity range for the uncompensated loop and the estimate (not a target)
    assert 0.08 < tracking["none"] < 0.14
    assert 0.08 < float(m.friction_estimate_rmse[n]) < 0.14
