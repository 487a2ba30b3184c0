"""Face features found in a scan's colour, as extra soft landmarks: the eyebrows' upper edge
(:mod:`facepipe.cues.brows`) and the lips' outer border (:mod:`facepipe.cues.lips`).

Both the cleanup stage (the forehead's outline follows the brows) and the register stage
(the refinement holds them) use them, so they live below both: importing a cue does not
import either stage's package, and a change to the registration does not change the
cleanup stage's code hash.
"""
