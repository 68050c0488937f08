mpf_localizer:
  ros__parameters:
    # Template store (.npz) built by `python -m mpf_ros build-map`. Loaded and validated on configure.
    map_path: ''
    # sensor_msgs/Image topic to localize from (sensor_msgs/CompressedImage with compressed:=true).
    image_topic: '/camera/image_raw'
    # Subscribe to sensor_msgs/CompressedImage instead of Image.
    compressed: false
    # Named engine preset; the parameters below override it.
    preset: 'paper'
    # Comma-separated subset of sad,hog,cnn,cnnd (the map must hold them).
    methods: 'sad,hog,cnn,cnnd'
    # none | mpf (paper rule) | mpf-code (the authors' later code rule)
    fusion: 'mpf'
    # Shortest sequence (frames); no match is published before it.
    s_min: 5
    # Longest sequence: size of the emission ring buffer (frames).
    s_max: 20
    # Quality-drop threshold that starts a shorter dynamic sequence.
    q_t: 0.1
    # Templates excluded around the best one in the quality ratio.
    r_window: 10
    # Largest forward step in templates per frame (transition window).
    v_max: 5
    # A match is accepted when its quality (lower is better) is <= this value. (changeable at run time)
    accept_threshold: 0.1
    # cpu | cuda: where the CNN runs (cuda needs a CUDA build of torch).
    device: 'cpu'
    # Threads of the CNN forward pass. 1 (default) leaves the other cores to the camera driver and DDS, which gave the steadiest latency on 2 cores; 0 = torch default (all cores).
    cnn_threads: 1
    # int8 (fast) | float32 (exact) HOG matching.
    hog_storage: 'int8'
    # reliable | best_effort, for the image subscription.
    qos_reliability: 'reliable'
    # History depth of the image subscription.
    qos_depth: 10
    # Frames waiting for processing; when full the oldest is dropped (and counted in /diagnostics).
    queue_size: 2
    # frame_id of the published template positions.
    map_frame: 'map'
    # Configure and activate at start-up (no lifecycle manager needed).
    autostart: false
