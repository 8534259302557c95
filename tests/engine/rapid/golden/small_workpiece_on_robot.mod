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
  LOCAL CONST zonedata zTrim:=[FALSE,0.3,0.3,0.3,0.03,0.3,0.03];
  PROC main()
    ConfL \On;
    MoveAbsJ [[-0.078,1.2554,7.868,-180,99.1233,-19.922],[9E9,9E9,9E9,9E9,9E9,
      9E9]],vAir,fine,tSpindle\WObj:=wModel;
    MoveL [[2.996,0.000,8.750],[0.000000,0.984808,0.173648,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[2.996,0.000,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vPlunge,fine,tSpindle\WObj:=wModel;
    MoveL [[2.687,1.441,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.656,2.543,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.251,3.027,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.217,2.781,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.406,1.866,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.980,0.503,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.980,-0.503,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.406,-1.866,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.217,-2.781,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.251,-3.027,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.656,-2.543,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.687,-1.441,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.996,0.000,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.852,0.969,-1.250],[0.000000,0.984808,0.173648,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.391,1.878,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.203,2.743,-1.250],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,fine,tSpindle\WObj:=wModel;
    MoveL [[1.203,2.743,8.750],[0.000000,0.984808,0.173648,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,0;
  ENDPROC
ENDMODULE
