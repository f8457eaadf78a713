"""Parallel-jaw grasps on fused clouds: gripper geometry and NMS (``gripper``), the weight-free antipodal
generator (``antipodal``), the optional learned Contact-GraspNet detector (``contact_graspnet``, extra 'cgn'),
uncertainty-aware selection (``selection``) and graspnetAPI dump files (``dump``).
Grasp quality against exact meshes lives in ``mg_factor.evaluation.grasp_quality``."""
