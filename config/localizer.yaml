mpf_localizer:
  ros__parameters:
    # Template store (.npz) built by `python -m mpf_ros build-map`. Loaded and checked on configure; the node uses the methods it holds.
    map_path: ''
    # The camera: sensor_msgs/Image, or sensor_msgs/CompressedImage when the name ends in /compressed (the image_transport convention, e.g. /camera/image_raw/compressed).
    image_topic: '/camera/image_raw'
    # robust (velocity-state model, calibrated confidence, geometric verification: accepted means the match is within the ground-truth tolerance; precision in-sample and leave-one-dataset-out in docs/results.md) or paper (the paper's method, accepted on its quality). docs/algorithm.md.
    preset: 'robust'
    # Where the CNN runs (cuda needs a CUDA build of torch).
    device: 'cpu'
    # What runs the CNN: auto (the fastest installed: onnxruntime, else torch; the log says which), torch, onnxruntime or openvino (an ONNX export of the bundled network, made on first use and cached by hash; docs/algorithm.md). A runtime that is not installed falls back to torch, logged.
    cnn_backend: 'auto'
    # Intra-op threads of the CNN's runtime. 1 leaves the other cores to the camera driver, DDS and the robot's own processes (the steadiest latency on 2 cores); 0 = the runtime's default (all cores).
    cnn_threads: 1
    # exact (every template, every frame) | fast (a candidate set per frame, for large maps; docs/algorithm.md, the map) | auto (fast from 30000 templates on).
    search: 'auto'
    # Extract the next frame while the current one is matched, on two threads: raises the frame rate the node keeps up with (on a second core), not the latency of a frame. Frames stay in order.
    pipeline: false
    # QoS reliability of the image subscription.
    qos_reliability: 'reliable'
    # Frames waiting to be processed (also the subscription's history depth); when full the oldest is dropped and counted in /diagnostics.
    queue_size: 2
    # frame_id of the published positions and poses.
    map_frame: 'map'
    # Publish /mpf/pose (geometry_msgs/PoseWithCovarianceStamped) for each accepted match when the map has x, y positions (a heading too with build-map --pose-topic); the covariance follows from the match's interval (Match.interval_low .. interval_high: its 95 % bound along the route).
    publish_pose: true
    # Also publish the pose there (e.g. /initialpose for Nav2 relocalisation), at most once every 10 s; '' = off.
    initialpose_topic: ''
    # Publish /mpf/debug_image (sensor_msgs/Image rgb8): the frame beside the matched template, with the verdict drawn on it.
    publish_debug_image: false
    # Configure and activate at start-up (no lifecycle manager needed).
    autostart: false
