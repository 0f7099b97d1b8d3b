# The carve-and-hold-out spec of the SCVC paper, Sec. V ("Carving and the sparse-axis flip").
# One document drives the training camera sampler, the leak guard and the evaluation buckets.
# Regions are quoted interval notation; "(" / ")" are open ends: the azimuth hole (20, 30) keeps 20 and 30 trained.
# This file is packaged as scvc_lightning/protocol/carve_default.yaml and copied verbatim to
# configs/protocol/carve.yaml (a test asserts the two are identical).
version: 1
description: "SCVC paper Sec. V carve: dense axes carved into bands, sparse axes flipped to non-official values"
axes:
  azimuth:                      # orbital azimuth H ("horizon"), official range +-75 deg
    fields: [azimuth]
    magnitude: true             # bands apply to |H|
    train: "[0, 62]"
    heldout:
      interp: "(20, 30)"        # interpolation hole inside the trained band
      extrap: "(62, 75]"        # beyond the trained envelope
  elevation:                    # official value 15 only; training renders the non-official 8
    fields: [elevation]
    magnitude: false
    train: "{0, 8}"
    heldout:
      extrap: "{15}"
  scale:                        # dolly distance in percent, official 115..200
    fields: [scale]
    magnitude: false
    train: "[100, 175]"
    heldout:
      interp: "(128, 142)"
      extrap: "(175, 200]"
  endpoint:                     # in-place reorientation; official values +-{2, 4, 6, 8, 10}
    fields: [endpoint_yaw, endpoint_pitch]
    magnitude: true             # a task with two endpoint values goes by the larger magnitude
    train: "{0, 3, 5, 7}"       # the flip: only non-official values are trained
    heldout:
      interp: "{4, 6}"
      extrap: "{8, 10}"
      pm2: "{2}"                # official +-2 lies below every trained value: its own small bucket
buckets:                        # unlisted axes must be nominal; in_dist = trained
  c2_azimuth/in_dist: {azimuth: in_dist}
  c2_azimuth/interp: {azimuth: interp}
  c2_azimuth/extrap: {azimuth: extrap}
  c1_dolly/in_dist: {scale: in_dist}
  c1_dolly/interp: {scale: interp}
  c1_dolly/extrap: {scale: extrap}
  c2_elevation/extrap: {elevation: extrap, azimuth: in_dist}
  compound/elev_az_hole: {elevation: extrap, azimuth: interp}
  compound/elev_az_beyond: {elevation: extrap, azimuth: extrap}
  c3_endpoint/interp: {endpoint: interp}
  c3_endpoint/extrap: {endpoint: extrap}
  c3_endpoint/pm2: {endpoint: pm2}
coverage:                       # Sec. V: a training set with no pairs beyond 31 deg floored on every severe cell
  severe_azimuth: {axis: azimuth, range: "[31, 62]"}
