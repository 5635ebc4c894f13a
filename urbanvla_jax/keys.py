"""The names of a policy's observation fields and of the model's inputs, spelled here only.

An observation (what the simulator or a robot gives a policy, batch first):
  images (B, C, h, w, 3) uint8, gnss_pose (B, 3) world metres / radians, nav_route (B, M, 2)
  world metres (padded), nav_route_len (B,) valid points; optionally turns (B, K, 3): the
  navigation app's turns as world x, y metres and +1 left / -1 right (rows of NaN padding), and
  image_time (B,): seconds on the robot's clock at which the images were captured (without it,
  frames sit at their nominal times, one decision apart).

The model's navigation inputs (``policy.transforms.model_inputs`` builds them, batch first):
  images (B, T, C, H, W, 3) uint8, frame_mask (B, T) bool, frame_time (B, T) seconds,
  azimuth (B, C) radians, camera_mask (B, C) bool, tokens (B, L) int32, token_mask (B, L) bool;
  roadbook (B, R, 2) egocentric metres when the model reads the roadbook's waypoints;
  scene (B, F) the simulator's privileged scene features, scaled, when the model reads them (the
  oracle-perception diagnostic; an observation then carries them as ``scene`` (B, F) too).
"""

OBSERVATION_KEYS = ("images", "gnss_pose", "nav_route", "nav_route_len")
TURNS_KEY = "turns"
IMAGE_TIME_KEY = "image_time"
OPTIONAL_OBSERVATION_KEYS = (TURNS_KEY, IMAGE_TIME_KEY)
# Dimensions of one robot's observation field, without the batch axis.
OBSERVATION_NDIM = {"images": 4, "gnss_pose": 1, "nav_route": 2, "nav_route_len": 0, TURNS_KEY: 2, IMAGE_TIME_KEY: 0}
INPUT_KEYS = ("images", "frame_mask", "frame_time", "azimuth", "camera_mask", "tokens", "token_mask")
ROADBOOK_KEY = "roadbook"
# What a policy's trajectory means (its input spec's ``trajectory_kind``): waypoint i is the pose
# i decisions ahead, executed by the tracking controller (``sim.env.track_motion``).
TRAJECTORY_KIND = "timed"
SCENE_KEY = "scene"
