"""Where the stages run: `base.py` (the `Engine` interface, `Stage`, the local engine), `choose.py`
(`engine_for`: the engine of a command's options) and `ray_engine.py` (the Ray engine, `pip install
"pram[ray]"`; the only module of pram that imports ray).
"""
