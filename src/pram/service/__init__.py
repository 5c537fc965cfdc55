"""`pram serve`: maps held in memory, localization over HTTP (Starlette + uvicorn).

app.py      routes, request checks and answers
maps.py     the loaded maps and their atomic reload
workers.py  the bounded queue and the fixed worker threads
metrics.py  Prometheus metrics
page.py     the page at / (drop an image, see its pose in the map's 3D view)
server.py   token, binding, uvicorn
"""
