id: cube_easy
