id: ycb_easy
