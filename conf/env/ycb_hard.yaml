id: ycb_hard
