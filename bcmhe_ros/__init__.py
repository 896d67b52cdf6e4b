"""bcmhe_ros: the distributed block-coordinate MHE of Flayac & Shames for 2D VIO landmark SLAM.

Four layers, imports running one way (eval -> bag -> ros -> core):

* ``core``: the estimator as plain Python (never imports rclpy): models, subproblems, arrival
  cost, window, landmark map, the estimator (``core.estimator.BcdMhe``), tick assembler;
* ``ros``: message conversions, QoS, the topic table, the parameter schema, the nodes;
* ``bag``: MCAP reading and writing, record, replay, run_bag, bag scoring;
* ``eval``: simulation studies, peers, benchmark, demo and the main job.
"""
