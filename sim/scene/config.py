"""`SceneConfig`: every setting of a scene build in one typed container.

`egophi.sim.scene.build.build_scene` takes one, `egophi-sim build-scene` generates its options from
its fields (and from the fields of the nested `ContactParams` and `DecompositionSettings`), and
`egophi.sim.label.scene_guard` rebuilds a scene from the one its manifest records. Errors name the
field (`SceneConfig.broad_pad`), not a command-line flag.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
from dataclasses import dataclass, field

from egophi.sim.core.errors import InputError
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.decompose import DecompositionSettings

PAIR_MODES = ("explicit", "contype")


@dataclass(frozen=True)
class SceneConfig:
    """How a scene is built from hands and an object.

    Attributes:
      contact: penalty-contact parameters; labels use its delta, the scene's solref its k, and
        its tau is stored for `label`.
      decomposition: CoACD and hull-cleaning settings of the convex pieces.
      broad_pad: broad-phase padding of the hand-vertex spheres, m, in [0, delta]: spheres have
        radius delta + broad_pad so that a vertex near true material the convex hulls miss
        still touches a hull (labels keep using delta); None: automatic, the largest measured
        true-to-hull miss of the object's parts rounded up to 0.5 mm, at least 0.5 mm.
      pair_mode: how sphere-piece collision pairs are declared: "explicit" (one <pair> each;
        MJX put_model linear in the pairs) or "contype" (contype/conaffinity filtering; MJX
        put_model quadratic in the body count, ~30 s for 2 x 634 spheres); same contacts.
      cull: with a sequence, drop hand vertices, pieces and hands that never come within the
        sphere radius of each other in any valid frame (bound tests; labels unchanged).
      max_pairs: MJX custom numeric max_geom_pairs: at most this many sphere-piece pairs per
        piece mesh are collided, nearest bounding spheres first (None: no cap; a cap below the
        true number of touching pairs drops contacts).
      max_contacts: MJX custom numeric max_contact_points: keep this many deepest contacts
        (None: no cap).
      cache_dir: decomposition cache directory (None: $EGOPHI_CACHE/coacd, else
        ~/.cache/egophi/coacd).
      use_cache: read and write the decomposition cache.
      require_closed: refuse parts whose mesh is not closed and consistently oriented (default:
        accept them; the mesh check picks the winding-number sign rule for such meshes).
      quality_samples: surface samples of the decomposition quality metrics.
    """

    contact: ContactParams = field(default_factory=ContactParams)
    decomposition: DecompositionSettings = field(default_factory=DecompositionSettings)
    broad_pad: float | None = None
    pair_mode: str = "explicit"
    cull: bool = True
    max_pairs: int | None = None
    max_contacts: int | None = None
    cache_dir: str | None = None
    use_cache: bool = True
    require_closed: bool = False
    quality_samples: int = 4000

    def validate(self) -> SceneConfig:
        """Check every field; returns self.

        Raises:
          InputError: naming the field and the value.
        """
        if not isinstance(self.contact, ContactParams):
            raise InputError(f"SceneConfig.contact must be a ContactParams, got {self.contact!r}")
        if not isinstance(self.decomposition, DecompositionSettings):
            raise InputError("SceneConfig.decomposition must be a DecompositionSettings, got "
                             f"{self.decomposition!r}")
        try:
            self.contact.validate()
        except ValueError as e:
            raise InputError(str(e)) from None
        delta = float(self.contact.delta)
        if self.pair_mode not in PAIR_MODES:
            raise InputError(f"SceneConfig.pair_mode must be one of {', '.join(PAIR_MODES)}, "
                             f"got {self.pair_mode!r}")
        pad = self.broad_pad
        if pad is not None and not (math.isfinite(pad) and 0.0 <= pad <= delta):
            raise InputError(f"SceneConfig.broad_pad must be in [0, contact.delta = {delta}] m, "
                             f"got {pad}")
        for name in ("max_pairs", "max_contacts", "quality_samples"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise InputError(f"SceneConfig.{name} must be a positive integer, got {value}")
        return self

    def replace(self, **changes) -> SceneConfig:
        """A copy with `changes`; `contact`/`decomposition` fields may be given by their own name.

        Raises:
          TypeError: a name that is no field of SceneConfig, ContactParams or
            DecompositionSettings.
        """
        nested = {"contact": {}, "decomposition": {}}
        own = {f.name for f in dataclasses.fields(self)}
        top = {}
        for key, value in changes.items():
            if key in own:
                top[key] = value
                continue
            for name in nested:
                if key in {f.name for f in dataclasses.fields(getattr(self, name))}:
                    nested[name][key] = value
                    break
            else:
                raise TypeError(f"SceneConfig has no field {key!r}")
        base = dataclasses.replace(self, **top)
        return dataclasses.replace(base, **{name: dataclasses.replace(getattr(base, name), **kw)
                                            for name, kw in nested.items() if kw})


def field_docs(cls) -> dict[str, str]:
    """Field name -> its text in the "Attributes:" section of a dataclass's Google docstring."""
    doc = inspect.getdoc(cls) or ""
    if "Attributes:" not in doc:
        return {}
    out, name = {}, None
    for line in doc.split("Attributes:", 1)[1].splitlines():
        if line and not line.startswith(" "):
            break  # the next section
        m = re.match(r"^ {2}(\w+):\s*(.*)$", line)
        if m:
            name = m[1]
            out[name] = m[2].strip()
        elif name and line.strip():
            out[name] += " " + line.strip()
    return out
