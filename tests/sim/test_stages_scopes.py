"""Each stage runs under `jax.named_scope(<stage name>)`, so a profile reads as the pipeline."""

import jax
import jax.numpy as jnp

from egophi.sim.label.stages import STAGES, batched


def test_batched_stage_carries_its_name_into_the_program():
    def broad_phase_probe(sa, x):
        return jnp.sin(x) * 2.0

    lowered = jax.jit(lambda x: batched(broad_phase_probe)(None, x)).lower(jnp.ones((4, 3)))
    text = lowered.as_text(debug_info=True)
    assert "/broad_phase_probe/" in text  # the op names, e.g. jit(<lambda>)/broad_phase_probe/...
    plain = jax.jit(lambda x: jax.vmap(broad_phase_probe, in_axes=(None, 0))(None, x))
    assert "/broad_phase_probe/" not in plain.lower(jnp.ones((4, 3))).as_text(debug_info=True)


def test_stage_names_are_the_pipeline():
    assert [s.__name__ for s in STAGES] == ["broad_phase", "candidates", "settle", "exact_query",
                                            "penalty", "reactions", "object_mask_stage"]
