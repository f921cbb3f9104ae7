"""The public modules whose ``__all__`` the API reference documents (conf.py, check_api.py)."""

PUBLIC_MODULES = {
    "koopfast": "Estimators, dictionaries, noise models, sensitivity and the exception tree.",
    "koopfast.robot": "Tracking laws, reference paths and the Koopman layer of the controller.",
    "koopfast.robot.rosbag": "Reading training data from ROS 1 and ROS 2 bags.",
    "koopfast.systems": "The simulated plants of the paper's studies.",
}

#: Names the issue requires an API entry for (qualified). A name in this list that the package
#: does not define yet (``estimate_noise`` comes with the noise-estimation branch) is reported
#: and skipped; every name in a module's ``__all__`` is checked regardless.
REQUIRED = [
    "koopfast.EDMDc",
    "koopfast.NoiseSensitivity",
    "koopfast.NoiseSensitivity.prediction_std",
    "koopfast.OnlineEstimator",
    "koopfast.DeconvolvedEDMDc",
    "koopfast.estimate_noise",
    "koopfast.robot.KoopmanController",
]
