"""The output text of a job: new values and generated blocks, applied by one splice."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

from spidp.emit.blocks import Block, block_edits
from spidp.emit.values import value_edits
from spidp.lang import ir
from spidp.lang.splice import splice


def render(program: ir.Program, params: Sequence[Any], values: Mapping[str, Any],
           blocks: Sequence[Block] = ()) -> str:
    """``program``'s text with ``values`` spliced into their literals and ``blocks`` inserted or
    replaced; every other byte as it was read."""
    edits = value_edits(params, values)
    if blocks:
        edits += block_edits(program.source.text, list(blocks), program.generated, program.line_comment)
    return splice(program.source.text, edits)
