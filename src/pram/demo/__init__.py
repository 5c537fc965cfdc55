"""A self-contained demo: a procedural textured room rendered into a posed-image dataset; and a synthetic
building of many rooms for benchmarks/scale.py.

scene.py             the room, its cameras and generate_scene (the dataset)
render.py            the renderer; texture.py the procedural textures
common.py            what the room and the building share: frames, camera, textured quads, poses, sensor noise
floorplan.py         the building's plan: corridor, rooms, identical offices, cells and portals
walk.py              the building's mapping walk and queries
building.py          the building's surfaces, rendered through its portals
building_dataset.py  generate_building (the dataset)
run.py               `pram demo`: generate, map, train, localize, evaluate, report
"""
