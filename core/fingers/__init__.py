"""Per-finger checks of a triangulated hand: `checks` (check_fingers: the rules, the temporal check and the optional
learned verifier, with reasons), `rules` (the anatomy rules and their thresholds, FingerCheckParams), `geometry`
(palm frames, chains and bone lengths), `temporal` (a finger against its neighbouring frames), `features` and
`verifier` (the learned verifier, off by default, and its shipped parameters, `verifier.json`)."""
