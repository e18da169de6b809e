"""Step 5: the capsule model refitted with the equatorial points (Sec. V)."""

from __future__ import annotations

import json

from capsule_actors.actors.steps.context import Script, StepContext


def model_update(ctx: StepContext) -> Script:
    """Refit the capsule with the equatorial points (Sec. V)."""
    res = yield from ctx.fit("modeler", "model_update", ctx.results["intraocular_points"],
                             params={"intraocular_weight": 1.0})
    if not res.ok:
        return False, res.reason, {}
    v = json.loads(res.values_json)
    ctx.results["capsule"].update(v)
    return True, "", v

