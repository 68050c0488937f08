mpf_localizer:
  ros__parameters:
    # Template store (.npz) built by `python -m mpf_ros build-map`. Loaded and validated on configure.
    map_path: ''
    # sensor_msgs/Image topic to localize from (sensor_msgs/CompressedImage with compressed:=true).
    image_topic: '/camera/image_raw'
    # Subscribe to sensor_msgs/CompressedImage instead of Image.
    compressed: false
    # Named engine preset: robust (velocity-state HMM, calibrated confidence, verification; docs/algorithm.md) or paper (faithful to the paper). The parameters below override it; their "unset" values ('' or -1) keep the preset's value.
    preset: 'robust'
    # Comma-separated subset of sad,hog,cnn,cnnd (the map must hold them).
    methods: 'sad,hog,cnn,cnnd'
    # none | mpf (paper rule) | mpf-code (the authors' later code rule) | weighted; '' = the preset's (paper: mpf)
    fusion: ''
    # Shortest sequence (frames); no match is published before it. -1 = the preset's (5).
    s_min: -1
    # Longest sequence: size of the emission ring buffer. -1 = the preset's (20).
    s_max: -1
    # Quality drop that starts a shorter dynamic sequence. -1 = the preset's (0.1).
    q_t: -1.0
    # Templates excluded around the best one in the quality ratio. -1 = the preset's (10).
    r_window: -1
    # Largest forward step in templates per frame. -1 = the preset's (5).
    v_max: -1
    # Templates per camera frame at the usual speed: the unit of the robust preset's speed classes (which already cover a stopped robot to 5x the mapping speed, so it rarely needs setting), or the centre of the step penalty of the window model. -1 = the preset's (1).
    reference_speed: -1.0
    # Robust preset: the velocity-state model's speed classes, comma-separated templates per frame in units of reference_speed, e.g. '0,0.5,1,1.5,2,3' to stop at 3x (classes above 3 are entered only from their neighbours; docs/algorithm.md). '' = the preset's (0,1/3,1/2,2/3,1,4/3,3/2,2,3,7/2,4,5).
    speed_classes: ''
    # Robust preset: moving speed classes slower than this are entered only from their neighbouring classes (a robot slows to a crawl through half speed or starts into it from a stop). 0 = none. -1 = the preset's (0.5).
    speed_free_min: -1.0
    # Robust preset: the speed classes a path may change to from any class at once, comma-separated like speed_classes; every other class (the crawl 1/3, the thirds 2/3 and 4/3, 5/2 when given, 7/2, 4x and 5x) is entered only from the classes beside it. 'all' = every class up to 3x. '' = the preset's (0,1/2,1,3/2,2,3).
    speed_free_classes: ''
    # Robust preset: log cost per frame for the velocity-state model's stationary states while the camera's view changes by more than a map step (a change that large cannot come from a camera that stood still; needs the sad method). 0 = off. -1 = the preset's (robust 2, paper 0).
    stop_view_cost: -1.0
    # Robust preset: on | off (or true | false). 'on' counts each frame as min(1, view change) frames of evidence and fades the memory by as much (a stop or a tunnel adds no new view; needs the sad method). '' = the preset's (robust on, paper off).
    view_evidence: ''
    # Robust preset: log cost per frame for the moving states of a template while the view changed by less than a quarter of what the map changes there (a still view at a textured place is a stop; needs the sad method). 0 = off. -1 = the preset's (robust 2, paper 0).
    move_view_cost: -1.0
    # Robust preset: on | off (or true | false). 'on' charges a moving state against what the map changes over the state's own step into the template (a path that coasts from a textured place into a stretch where the map stood still, a station the mapping robot waited at, is charged too). '' = the preset's (robust on, paper off).
    move_view_span: ''
    # Robust preset: log cost per frame for a stationary state that was stationary the frame before too while the view changed by more than a map step over those two frames (a half-speed robot is not held still). 0 = off; -1 = the preset's (robust 2, paper 0). Needs the sad method.
    stay_view_cost: -1.0
    # on | off (or true | false). 'on' counts the frames of a path that stands still by the evidence they held (a stopped camera adds next to none), so a stopped robot keeps the confidence it had when it stopped. '' = the preset's (robust on, paper off).
    stationary_by_evidence: ''
    # Paper preset: a match is accepted when its quality (lower is better) is <= this value. -1 = the preset's (0.1). (changeable at run time)
    accept_threshold: -1.0
    # Robust preset: a match is accepted when its confidence (posterior probability of being within +-1 template, higher is better) is >= this value, 0..1. -1 = the preset's (0.99). (changeable at run time)
    accept_confidence: -1.0
    # A match is accepted only once the traverse (since the start or a reset) holds this many frames of evidence (a frame counts min(1, view change) with view_evidence): over its first few frames a wrong place can match them all. 0 = from the first match. -1 = the preset's (robust 10, paper 0). (changeable at run time)
    accept_min_evidence: -1.0
    # path | window | window-at-stop: which template is reported. 'path' the best path's end (the paper's); 'window' the template whose +-confidence radius window holds the most posterior mass (the report most likely to be within it); 'window-at-stop' that only while the path stands still and the view changed by less than the slowest moving class would change it (a stop between two map frames splits the posterior between them). '' = the preset's (path in both).
    match_on: ''
    # on | off (or true | false). 'on' accepts only a match that continues the previous frame's match at the path's speed, to within one template: a frame at which the estimate jumped is published, not yet accepted. '' = the preset's (robust on, paper off). (changeable at run time)
    accept_continuity: ''
    # Robust preset: every match is checked again this many frames later against the best path then; the share of recent matches it moved by more than the confidence radius discounts the confidence (a matcher that often revises itself is trusted less). 0 = off; -1 = the preset's (robust 10, paper 0); at most s_max - 1.
    hindsight_frames: -1
    # cpu | cuda: where the CNN runs (cuda needs a CUDA build of torch).
    device: 'cpu'
    # Threads of the CNN forward pass. 1 (default) leaves the other cores to the camera driver and DDS, which gave the steadiest latency on 2 cores; 0 = torch default (all cores).
    cnn_threads: 1
    # int8 (fast) | float32 (exact) HOG matching.
    hog_storage: 'int8'
    # exact (every template every frame) | fast (a candidate set per frame, for large maps: docs/algorithm.md, the map) | auto (fast from 30000 templates on).
    search: 'auto'
    # Fast path: templates taken from the coarse indices per frame (1..100000).
    fast_candidates: 256
    # Fast path: random templates scored every frame for the map's statistics (1..100000).
    fast_sample: 512
    # Fast path: at most this many live templates whose successors stay in the set (1..100000).
    fast_beam: 128
    # Fast path, robust preset: templates taken from the coarse indices while the previous frame's confidence is below 0.5 (a lost robot is found again through them; 1..100000, at least fast_candidates are taken).
    fast_wide_candidates: 1024
    # Fast path: folder where the index it builds from the map on configure (coarse indices, int8 rows) is kept, keyed by the map's checksums, and loaded from on the next configure with the same map (about 1-2 s instead of 17 s at 100 000 templates). 'default' = $XDG_CACHE_HOME/mpf_ros/fast_index (~/.cache/mpf_ros/fast_index); '' = no cache.
    fast_index_cache: 'default'
    # Skip (and count as rejected) frames whose aspect ratio differs from the map's reference frames by more than 5 % (another camera, crop or rotation); any resolution at the same aspect is fine.
    check_frame_aspect: true
    # reliable | best_effort, for the image subscription.
    qos_reliability: 'reliable'
    # History depth of the image subscription.
    qos_depth: 10
    # Run extraction and matching as two stages on their own threads: the next frame's descriptors are extracted while the current one is matched (on a second core), which raises the frame rate the node keeps up with, not the latency of a frame (each still waits for its own extraction and matching). Frames stay in order; at most one extracted frame waits for the matcher.
    pipeline: false
    # Frames waiting for processing; when full the oldest is dropped (and counted in /diagnostics).
    queue_size: 2
    # frame_id of the published template positions and poses.
    map_frame: 'map'
    # Publish /mpf/pose (geometry_msgs/PoseWithCovarianceStamped) for each accepted match when the map has x, y positions (and a heading, from build-map --pose-topic); covariance from the template spacing and the confidence.
    publish_pose: true
    # Also publish the pose there (e.g. '/initialpose' for Nav2 relocalisation), at most once per initialpose_period seconds; '' = off.
    initialpose_topic: ''
    # Seconds between two poses on initialpose_topic. (changeable at run time)
    initialpose_period: 10.0
    # Publish /mpf/debug_image (sensor_msgs/Image rgb8): the query frame beside the matched template, with the match drawn on it.
    publish_debug_image: false
    # Configure and activate at start-up (no lifecycle manager needed).
    autostart: false
