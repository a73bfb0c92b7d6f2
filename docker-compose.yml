# Placeholder until the service issue lands (api, worker and redis with health checks).
# Today the project runs embedded: `make demo`, or `himo undistort SCENE.h5 -o RESULT.h5`.
services: {}
