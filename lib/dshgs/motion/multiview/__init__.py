"""Stage 04's multi-view motion test: tracks chained from 02's pairs (tracks), triangulated
in float64 (triangulate), judged against the static scene (verify: reprojection with the
aperture weights of aperture, depth order, the ground contact of contact), and the verdicts
turned into new dynamic masks (refine)."""
