"""A self-contained demo: a procedural textured room rendered into a posed-image dataset.

scene.py    the room, its cameras and generate_scene (the dataset)
render.py   the renderer; texture.py the procedural textures
run.py      `pram demo`: generate, map, train, localize, evaluate, report
"""
