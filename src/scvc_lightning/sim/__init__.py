"""The simulator package: the only one that imports robosuite or MuJoCo (lazily, inside functions).

``backend``   the offscreen GL backend check (one clear :class:`RenderBackendError`)
``env``       Panda + OSC_POSE env wrapper: state save/restore, agentview placement, upright renders, proprio
``servo``     the saturated proportional OSC_POSE law every scripted expert shares
``experts``   seeded scripted experts (Lift, Stack, PickPlaceCan) and their noisy "rollout" variant
``episodes``  episode recording, Monte-Carlo values, atomic ``.npz`` files
``pairs``     pair rows and the 4 (+2 wrist) renders of one same-state pair
``render``    ``scvc render``: episodes -> pair manifest -> shards, parallel and resumable
"""
