id: ycb_medium
