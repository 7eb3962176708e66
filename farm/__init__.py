"""Render-farm bakes: the Flamenco job type (flamenco/prt_bake.js, job type
``prt-bake``) and the client that submits it (submit.py, stdlib only).
docs/farm.md is the farm admin's guide."""
