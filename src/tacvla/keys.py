"""Names shared by every producer and consumer of data: the simulator, the recorder, the
dataset reader, the models, the server and the robot client.

Keys follow LeRobot's dataset naming so that a recorded frame, a simulator observation and
a request sent by a robot are the same dictionary. Never spell these strings elsewhere.
"""

FPS = 10  # every stream is recorded and controlled at 10 Hz (paper, section III-C)

FRONT_CAMERA = "front"
WRIST_CAMERA = "wrist"
CAMERAS: tuple[str, ...] = (FRONT_CAMERA, WRIST_CAMERA)


def image_key(camera: str) -> str:
    """`observation.images.<camera>`: an (H, W, 3) uint8 RGB frame."""
    return f"observation.images.{camera}"


def image_feature_key(camera: str) -> str:
    """`observation.image_features.<camera>`: (h, w, C) float cells of a frozen vision tower,
    computed once per recorded frame (`tacvla.data.features`) in place of the image."""
    return f"observation.image_features.{camera}"


FRONT_IMAGE = image_key(FRONT_CAMERA)
WRIST_IMAGE = image_key(WRIST_CAMERA)
IMAGE_KEYS: tuple[str, ...] = tuple(image_key(c) for c in CAMERAS)

STATE = "observation.state"  # (S,) float32 proprioception
TACTILE = "observation.tactile"  # (15, 8) float32, calibrated sensor counts (0-255 scale)
POINT_CLOUD = "observation.point_cloud"  # (N, 3) float32, world frame, metres (DP3 only)
# (9,) float32, privileged simulator state (LeRobot's name for it): the object's position
# and the first two columns of its rotation. Recorded for diagnosis; no method reads it.
ENVIRONMENT_STATE = "observation.environment_state"
ACTION = "action"  # (A,) float32 per frame; (H, A) as a chunk
ACTION_IS_PAD = "action_is_pad"  # (H,) bool: chunk steps past the episode's end
# (K, A) float32, robot units: actions the previous chunk planned and has not run, which a
# re-planned chunk must start with (`ActionChunkBroker(commit_steps=K)`; TacVLA only)
ACTION_PREFIX = "action_prefix"
PROMPT = "prompt"  # str: the task's instruction (LeRobot stores it as `task`)
TASK = "task"  # LeRobot's name for the prompt in a dataset frame

TACTILE_SHAPE: tuple[int, int] = (15, 8)
