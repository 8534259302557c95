MODULE TRIM_GOLDEN1
  ! golden test program
  ! job GOLDEN1, order O-1, created 2026-01-01T00:00:00Z
  PERS tooldata tSpindle:=[FALSE,[[750.000,0.000,1000.000],[0.000000,0.000000,
    1.000000,0.000000]],[0.5,[0.000,0.000,40.000],[1.000000,0.000000,0.000000,
    0.000000],0,0,0]];
  PERS wobjdata wModel:=[TRUE,TRUE,"",[[0.000,0.000,60.000],[1.000000,0.000000,
    0.000000,0.000000]],[[0.000,0.000,0.000],[1.000000,0.000000,0.000000,
    0.000000]]];
  LOCAL CONST speeddata vTrim:=[22,500,5000,1000];
  LOCAL CONST speeddata vPlunge:=[10,500,5000,1000];
  LOCAL CONST speeddata vAir:=[100,500,5000,1000];
  LOCAL CONST speeddata vTrim_20:=[20,500,5000,1000];
  LOCAL CONST speeddata vTrim_16:=[16,500,5000,1000];
  LOCAL CONST speeddata vTrim_12:=[12,500,5000,1000];
  LOCAL CONST zonedata zTrim:=[FALSE,0.3,0.3,0.3,0.03,0.3,0.03];
  PROC main()
    ConfL \On;
    MoveAbsJ [[-0.1469,1.1935,7.9309,-180,99.1244,-39.8531],[9E9,9E9,9E9,9E9,
      9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    MoveL [[3.001,0.000,8.750],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[3.001,0.000,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vPlunge,fine,tSpindle\WObj:=wModel;
    MoveL [[2.862,0.979,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.382,1.856,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.653,2.529,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.742,2.929,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-0.249,3.011,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.213,2.766,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.046,2.223,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.657,1.438,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.980,0.497,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.980,-0.497,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.657,-1.438,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.046,-2.223,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.213,-2.766,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-0.249,-3.011,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.742,-2.929,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.653,-2.529,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.382,-1.856,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.862,-0.979,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[3.001,0.000,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.861,0.977,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.385,1.862,-1.250],[0.000000,0.939693,0.342020,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim_20,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.646,2.518,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim_16,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.205,2.748,-1.250],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim_12,fine,tSpindle\WObj:=wModel;
    MoveL [[1.205,2.748,8.750],[0.000000,0.939693,0.342020,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,0;
  ENDPROC
ENDMODULE
