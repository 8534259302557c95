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
    MoveAbsJ [[-0.1749,1.1487,7.9764,-180,99.1251,-49.8251],[9E9,9E9,9E9,9E9,
      9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    MoveL [[2.996,0.000,8.750],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[2.996,0.000,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vPlunge,fine,tSpindle\WObj:=wModel;
    MoveL [[2.669,1.444,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.660,2.540,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.251,3.024,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.219,2.779,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.395,1.864,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.984,0.501,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.984,-0.501,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.395,-1.864,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.219,-2.779,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.251,-3.024,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.660,-2.540,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.669,-1.444,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,
      -1,0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.996,0.000,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.852,0.979,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.385,1.861,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.203,2.743,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,fine,tSpindle\WObj:=wModel;
    MoveL [[1.203,2.743,8.750],[0.000000,0.906308,0.422618,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,0;
  ENDPROC
ENDMODULE
